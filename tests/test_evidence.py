"""Results a researcher can defend: per-anchor files, the paired bootstrap, one report over many files,
the paper's layout and the paper's numbers beside a reproduction.

The statistical tests use small synthetic tables (results rows and per-anchor files written
with the harness's own writers), so each property is checked against a known answer; one
real sweep on the bundled PAVE sample checks that every run kind writes its per-anchor file.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest

torch = pytest.importorskip("torch")

from tsfreq.errors import InputError  # noqa: E402
from tsfreq.training.harness.evidence import (  # noqa: E402
    BETTER,
    SAME,
    WORSE,
    anchor_errors,
    mean_interval,
    one_std_tie,
    paired_bootstrap,
    read_anchor_file,
    verdict,
)
from tsfreq.training.harness.paper import paper_numbers  # noqa: E402
from tsfreq.training.harness.report import write_report  # noqa: E402
from tsfreq.training.harness.results import (  # noqa: E402
    anchor_bytes,
    anchor_table,
    read_results,
    write_anchor_file,
    write_results,
)

# --------------------------------------------------------------------------- synthetic results


def make_results(path: Path, errors: dict[tuple[float, int], np.ndarray], scenes: list[str], *,
                 model: str = "m", model_name: str = "e2edriver", dataset: str = "pave", schedule: str = "epochs",
                 val_hash: str = "val-1", fde: dict[tuple[float, int], np.ndarray] | None = None,
                 rows_extra: dict[tuple[float, int], dict[str, Any]] | None = None) -> Path:
    """A results file with one run per (hz, seed) whose per-anchor ADE@3s errors are ``errors[(hz, seed)]``."""
    rows = []
    ids = [f"{dataset}/{s}/{i}" for i, s in enumerate(scenes)]
    for (hz, seed), values in errors.items():
        run_id = hashlib.sha256(f"{path}{model}{dataset}{schedule}{hz}{seed}".encode()).hexdigest()[:20]
        f = (fde or {}).get((hz, seed), 2.5 * values)
        table = anchor_table(ids, {"ade_3s": values, "fde_3s": f})
        files = write_anchor_file(path, run_id, anchor_bytes(table))
        row = {"run_id": run_id, "dataset": dataset, "model": model, "model_name": model_name, "contract": "e2edriver",
               "schedule": schedule, "hz": float(hz), "hz_label": f"{hz:g}", "seed": seed,
               "ade_3s": float(np.nanmean(values)), "fde_3s": float(np.nanmean(f)), "steps": 10, "params": 1000,
               "val_hash": val_hash, "val_rows": len(ids), "diverged": False, "pairs": "[]", "eval_counts": "{}",
               "val_hz": 10.0, **files, **(rows_extra or {}).get((hz, seed), {})}
        rows.append(row)
    write_results(path, rows)
    return path


def _scenes(n_scenes: int, per_scene: int) -> list[str]:
    return [f"s{k}" for k in range(n_scenes) for _ in range(per_scene)]


# --------------------------------------------------------------------------- the bootstrap itself


def test_the_bootstrap_interval_equals_the_exact_bootstrap_distribution_of_a_small_table() -> None:
    """Five anchors, one seed: all 5^5 resamples enumerated by hand give the exact percentile interval."""
    a = np.array([[1.0, 2.0, 4.0, 3.0, 5.0]])
    b = np.array([[1.5, 2.0, 3.0, 3.5, 4.0]])
    d = (a - b)[0]
    exact = np.array([d[list(idx)].mean() for idx in itertools.product(range(5), repeat=5)])
    lo, hi = np.percentile(exact, (2.5, 97.5))
    res = paired_bootstrap(a, b, None, n_resamples=40_000, rng=np.random.default_rng(1))
    assert res.diff == pytest.approx(d.mean())
    # Monte-Carlo error of a 2.5% quantile with 40k draws is well under 0.05 here (the distribution's step is 0.1)
    assert res.lo == pytest.approx(lo, abs=0.05) and res.hi == pytest.approx(hi, abs=0.05)
    # and its spread is the plug-in standard error sqrt(sum (d - mean)^2) / n
    draws = paired_bootstrap(a, b, None, n_resamples=40_000, rng=np.random.default_rng(2))
    se = np.sqrt(((d - d.mean()) ** 2).sum()) / d.size
    assert (draws.hi - draws.lo) / (2 * 1.96) == pytest.approx(se, rel=0.15)
    assert res.verdict == SAME


def test_the_same_seed_gives_the_same_interval_and_another_seed_a_close_one() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.gamma(2.0, 1.0, (2, 300)), rng.gamma(2.0, 1.0, (2, 300))
    one = paired_bootstrap(a, b, None, 500, np.random.default_rng(7))
    assert one == paired_bootstrap(a, b, None, 500, np.random.default_rng(7))
    other = paired_bootstrap(a, b, None, 500, np.random.default_rng(8))
    assert other != one and other.lo == pytest.approx(one.lo, abs=0.05)


def test_scene_clustering_widens_the_interval_on_correlated_anchors() -> None:
    """20 scenes x 10 anchors whose differences share a scene effect: the anchors are not 200 independent draws."""
    rng = np.random.default_rng(3)
    scenes = _scenes(20, 10)
    scene_effect = np.repeat(rng.normal(0.0, 0.3, 20), 10)
    b = rng.gamma(4.0, 0.25, (1, 200))
    a = b + scene_effect + rng.normal(0.0, 0.02, (1, 200))
    clustered = paired_bootstrap(a, b, scenes, 4000, np.random.default_rng(0))
    naive = paired_bootstrap(a, b, None, 4000, np.random.default_rng(0))
    assert clustered.scenes == 20 and naive.scenes == 200
    assert (clustered.hi - clustered.lo) > 2.5 * (naive.hi - naive.lo)  # about sqrt(10) wider
    # on independent anchors the two agree
    a2 = b + rng.normal(0.0, 0.3, (1, 200))
    c2 = paired_bootstrap(a2, b, scenes, 4000, np.random.default_rng(0))
    n2 = paired_bootstrap(a2, b, None, 4000, np.random.default_rng(0))
    assert (c2.hi - c2.lo) == pytest.approx(n2.hi - n2.lo, rel=0.3)


def test_verdict_words() -> None:
    assert verdict(-0.3, -0.1) == BETTER and verdict(0.1, 0.2) == WORSE and verdict(-0.1, 0.1) == SAME


def test_one_scene_and_one_seed_give_no_interval_and_no_verdict() -> None:
    a, b = np.array([[1.0, 2.0, 3.0]]), np.array([[2.0, 3.0, 4.0]])
    res = paired_bootstrap(a, b, ["s", "s", "s"], 200)
    assert res.diff == pytest.approx(-1.0) and np.isnan(res.lo) and res.verdict == SAME
    two_seeds = paired_bootstrap(np.vstack([a, a + 0.1]), np.vstack([b, b]), ["s", "s", "s"], 200)
    assert two_seeds.verdict == BETTER  # two seeds: the seeds are resampled


def test_nan_anchors_are_left_out_of_both_sides() -> None:
    a = np.array([[1.0, np.nan, 3.0]])
    b = np.array([[2.0, 5.0, np.nan]])
    res = paired_bootstrap(a, b, None, 100)
    assert res.anchors == 1 and res.diff == pytest.approx(-1.0)
    mean, lo, hi = mean_interval(np.array([[1.0, 1.0, np.nan]]))
    assert (mean, lo, hi) == (1.0, 1.0, 1.0)


# --------------------------------------------------------------------------- through the report


def planted(tmp_path: Path) -> tuple[Path, dict[tuple[float, int], np.ndarray]]:
    """3 seeds x 4 frequencies; 8 Hz is 2% better than 10 Hz on every anchor; seed effects (the shared
    initialisation) move whole runs by several percent, the same way at every frequency."""
    rng = np.random.default_rng(11)
    scenes = _scenes(60, 8)
    base = rng.gamma(3.0, 0.4, len(scenes))
    seed_factor = {0: 1.00, 1: 1.07, 2: 0.94}
    shape = {2.0: 1.10, 5.0: 1.03, 8.0: 0.98, 10.0: 1.0}
    errors = {}
    for hz, seed in itertools.product(shape, seed_factor):
        noise = rng.normal(0.0, 0.004, len(scenes))
        errors[(hz, seed)] = base * seed_factor[seed] * shape[hz] * (1 + noise)
    return make_results(tmp_path / "results.parquet", errors, scenes), errors


def test_a_planted_two_percent_improvement_is_detected_where_the_one_std_rule_calls_a_tie(tmp_path: Path) -> None:
    results, errors = planted(tmp_path)
    means = {k: float(v.mean()) for k, v in errors.items()}
    m8 = [means[(8.0, s)] for s in range(3)]
    m10 = [means[(10.0, s)] for s in range(3)]
    assert one_std_tie(float(np.mean(m8)), float(np.std(m8, ddof=1)), float(np.mean(m10)),
                       float(np.std(m10, ddof=1)))  # the old rule: a tie
    files = write_report(results, tmp_path / "report", plots=False, resamples=1000)
    evidence = pl.read_csv(files.evidence_csv)
    row = evidence.filter((pl.col("hz") == 8.0) & (pl.col("vs") == "highest")).row(0, named=True)
    assert row["verdict"] == BETTER and row["hi_pct"] < 0
    assert row["diff_pct"] == pytest.approx(-2.0, abs=0.1) and row["lo_pct"] < -2.0 < row["hi_pct"]
    assert row["seeds"] == 3 and row["paired_seeds"] and row["scenes"] == 60
    worse = evidence.filter((pl.col("hz") == 2.0) & (pl.col("vs") == "best")).row(0, named=True)
    assert worse["verdict"] == WORSE
    best = pl.read_csv(files.best_csv).row(0, named=True)
    assert best["best_hz"] == 8.0 and best["tie"] is False and best["tie_rule"] == "paired bootstrap"
    assert best["vs_highest"] == BETTER and str(best["best_set"]) == "8"
    text = files.markdown.read_text()
    assert "## Paired evidence" in text and "| 8 | 3 | 480 (60) | -2.02% [-2.08%, -1.97%] | better |" in text
    assert "| 10 | 3 | 480 (60) | – | reference |" in text
    # the report is reproducible: the same seed gives the same numbers, another seed other ones
    again = write_report(results, tmp_path / "again", plots=False, resamples=1000)
    assert again.evidence_csv is not None and again.evidence_csv.read_bytes() == files.evidence_csv.read_bytes()
    other = write_report(results, tmp_path / "other", plots=False, resamples=1000, seed=5)
    assert other.evidence_csv is not None and other.evidence_csv.read_bytes() != files.evidence_csv.read_bytes()


def test_a_changed_per_anchor_file_is_refused_naming_file_and_field(tmp_path: Path) -> None:
    results, _ = planted(tmp_path)
    row = read_results(results)[0]
    path = results.parent / row["anchors_path"]
    table = read_anchor_file(results, row)
    errors = table.column("ade_3s").to_numpy().copy()
    errors[0] += 0.5
    path.write_bytes(anchor_bytes(anchor_table(table.column("anchor").to_pylist(), {"ade_3s": errors})))
    with pytest.raises(InputError, match=r"anchors_sha256.*the file changed|sha256 .* differs"):
        write_report(results, tmp_path / "report", plots=False, resamples=10)
    path.unlink()
    with pytest.raises(InputError, match="missing"):
        write_report(results, tmp_path / "report", plots=False, resamples=10)


def test_a_per_anchor_path_that_leaves_its_folder_is_refused(tmp_path: Path) -> None:
    results, _ = planted(tmp_path)
    rows = read_results(results)
    for bad in ("../elsewhere.parquet", "anchors/../../x.parquet", "anchors/results/../x.parquet", "/etc/x"):
        rows[0]["anchors_path"] = bad
        write_results(results, rows)
        with pytest.raises(InputError, match=r"anchors_path.*leaves"):
            write_report(results, tmp_path / "report", plots=False, resamples=10)


def test_results_without_per_anchor_files_fall_back_to_the_one_std_rule(tmp_path: Path) -> None:
    results, _ = planted(tmp_path)
    rows = read_results(results)
    for r in rows:
        r["anchors_path"] = r["anchors_sha256"] = None
    write_results(results, rows)
    files = write_report(results, tmp_path / "report", plots=False)
    best = pl.read_csv(files.best_csv).row(0, named=True)
    assert best["tie_rule"] == "one std" and best["tie"] is True
    assert "no per-anchor errors" in files.markdown.read_text()


def test_one_report_over_a_folder_of_results_files_checks_their_val_sets(tmp_path: Path) -> None:
    scenes = _scenes(10, 3)
    rng = np.random.default_rng(0)
    runs = {(hz, s): rng.gamma(3.0, 0.4, 30) for hz in (2.0, 10.0) for s in (0, 1)}
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    make_results(tmp_path / "a" / "results.parquet", runs, scenes, model="e2e", model_name="e2edriver")
    make_results(tmp_path / "b" / "results.parquet", runs, scenes, model="ssr", model_name="tiny-ssr",
                 dataset="waymo", val_hash="val-2")
    files = write_report(tmp_path, tmp_path / "report", plots=True, resamples=200)
    best = pl.read_csv(files.best_csv)
    assert sorted(best["model"].to_list()) == ["e2e", "ssr"]
    assert files.evidence_csv is not None and pl.read_csv(files.evidence_csv)["model"].n_unique() == 2
    assert "2 results files" in files.markdown.read_text()
    assert len(files.response_plots) == 2  # one frequency-response figure per dataset
    # the same model on two val sets cannot be compared frequency by frequency
    (tmp_path / "c").mkdir()
    make_results(tmp_path / "c" / "results.parquet", {(5.0, 0): runs[(2.0, 0)]}, scenes, model="e2e",
                 val_hash="val-other")
    with pytest.raises(InputError, match="different val sets"):
        write_report(tmp_path, tmp_path / "report2", plots=False, resamples=10)
    # the same run key with another run id in two files is refused
    with pytest.raises(InputError, match="no results file"):
        write_report(tmp_path / "nowhere", tmp_path / "r3", plots=False)


def test_anchor_lists_must_match_within_a_group(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    results = make_results(tmp_path / "results.parquet", {(2.0, 0): rng.random(6), (10.0, 0): rng.random(6)},
                           _scenes(3, 2))
    rows = read_results(results)
    row = rows[0]
    table = read_anchor_file(results, row)
    other = anchor_table([f"pave/x/{i}" for i in range(6)], {"ade_3s": table.column("ade_3s").to_numpy()})
    row.update(write_anchor_file(results, row["run_id"], anchor_bytes(other)))
    write_results(results, rows)
    with pytest.raises(InputError, match="other val anchors"):
        write_report(results, tmp_path / "report", plots=False, resamples=10)


# --------------------------------------------------------------------------- the paper's layout and numbers


def test_the_paper_layout_tables_in_markdown_csv_and_latex(tmp_path: Path) -> None:
    results, _ = planted(tmp_path)
    rows = read_results(results)
    rows[0]["diverged"] = True  # 2 Hz seed 0
    write_results(results, rows)
    files = write_report(results, tmp_path / "report", plots=False, resamples=100)
    text = files.markdown.read_text()
    assert "## Paper layout" in text and "### 3-second prediction · epochs" in text
    assert "| model | freq. | pave (10 Hz eval.) ADE | FDE |" in text
    assert " †1 |" in text  # the diverged run is marked
    layout = pl.read_csv(files.layout_csv)
    assert layout.filter(pl.col("best"))["hz"].to_list() == [8.0]
    tex = next(p for p in files.latex if p.name == "table_3s.tex").read_text()
    assert "\\begin{tabular}" in tex and "\\end{tabular}" in tex and "\\toprule" in tex
    assert "\\textbf{" in tex and "$^\\dagger$" in tex and "8\\,Hz" in tex


def test_the_paper_numbers_are_shipped_with_their_sources() -> None:
    paper = paper_numbers()
    assert set(paper["table"].unique()) == {"future_3s", "future_5s", "iteration_matched"}
    assert paper.filter(pl.col("table") == "future_3s").height == 76
    assert paper.filter(pl.col("table") == "future_5s").height == 54
    assert paper.filter(pl.col("table") == "iteration_matched").height == 9
    row = paper.filter((pl.col("table") == "future_3s") & (pl.col("model") == "e2edriver")
                       & (pl.col("dataset") == "pave") & (pl.col("hz") == 10)).row(0, named=True)
    assert (row["ade"], row["ade_std"], row["fde"], row["best"]) == (1.049, 0.007, 2.397, True)
    assert row["source"] == "tab:future_3s, row E2EDriver 10 Hz, PAVE columns"
    im = paper.filter((pl.col("table") == "iteration_matched") & (pl.col("model") == "tiny-ssr")
                      & (pl.col("dataset") == "pave")).row(0, named=True)
    assert (im["hz"], im["epochs"], im["vs_hz"], im["vs_epochs"], im["delta_ade_pct"]) == (15, 16, 20, 12, -2.04)


def test_compare_paper_on_the_papers_own_numbers_shows_zero_differences(tmp_path: Path) -> None:
    paper = paper_numbers().filter((pl.col("table") == "future_3s") & (pl.col("model") == "e2edriver")
                                   & (pl.col("dataset") == "pave") & pl.col("hz").is_not_null())
    scenes = _scenes(4, 2)
    errors = {(float(r["hz"]), s): np.full(8, float(r["ade"])) for r in paper.iter_rows(named=True) for s in (0, 1)}
    fde = {(float(r["hz"]), s): np.full(8, float(r["fde"])) for r in paper.iter_rows(named=True) for s in (0, 1)}
    results = make_results(tmp_path / "results.parquet", errors, scenes, model="E2E", fde=fde)
    files = write_report(results, tmp_path / "report", plots=False, resamples=50, compare="paper")
    compared = pl.read_csv(files.compare_csv)
    assert compared.height == 2 * paper.height
    assert compared["diff"].abs().max() < 1e-12 and compared["paper_in_interval"].all()
    best = pl.read_csv(files.compare_best_csv).row(0, named=True)
    assert best["paper_best_hz"] == best["ours_best_hz"] == 10.0 and best["same"]
    assert "## Beside the paper" in files.markdown.read_text()


# --------------------------------------------------------------------------- a real sweep


@pytest.fixture(scope="module")
def sweep(pave_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from test_harness import HistoryMLP, mse  # noqa: F401  (registers test-history-mlp)

    from tsfreq.training.harness.config import parse_config
    from tsfreq.training.harness.sweep import run_sweep

    folder = tmp_path_factory.mktemp("evidence-sweep")
    data = {"hz": [2, 10], "seeds": [0, 1], "threads": 1,
            "dataset": [{"name": "pave", "root": str(pave_root), "manifests": "manifests"}],
            "model": [{"name": "test-history-mlp", "preset": "modes"}],
            "protocol": {"lr": 1e-2, "batch_size": 16, "epochs": 1}}
    config = parse_config(data, folder)
    threads = torch.get_num_threads()
    try:
        first = run_sweep(config, show_progress=False)
        again = run_sweep(config, show_progress=False)
    finally:
        torch.set_num_threads(threads)
    return {"config": config, "first": first, "again": again}


def test_every_run_and_baseline_of_a_sweep_writes_its_per_anchor_file(sweep: dict[str, Any]) -> None:
    import pyarrow.parquet as pq

    from tsfreq.training.harness.sweep import val_partition

    config = sweep["config"]
    rows = read_results(config.results)
    assert len(rows) == 4 + 3
    val = val_partition(config.datasets[0].manifests, "pave", "e2edriver")
    ids = pq.read_table(val / "manifest.parquet", columns=["sample_id"]).column("sample_id").to_pylist()
    for row in rows:
        anchors, scenes, errors = anchor_errors(config.results, row)  # the sha256 is checked
        assert row["anchors_path"] == f"anchors/results/{row['run_id']}.parquet"
        assert anchors == ids and scenes == [a.rsplit("/", 1)[0] for a in ids]
        for metric in ("ade_3s", "fde_3s", "ade_5s"):
            assert float(np.nanmean(errors[metric])) == pytest.approx(row[metric], rel=1e-9)
        if row["schedule"] != "baseline":
            assert float(np.nanmean(errors["min_ade_3s"])) == pytest.approx(row["min_ade_3s"], rel=1e-9)


def test_a_resumed_sweep_keeps_the_per_anchor_files(sweep: dict[str, Any], tmp_path: Path) -> None:
    config = sweep["config"]
    assert sweep["again"].ran == [] and len(sweep["again"].skipped) == 4
    rows = read_results(config.results)
    for row in rows:
        read_anchor_file(config.results, row)
    files = write_report(config.results, tmp_path / "report", resamples=200, html=True)
    evidence = pl.read_csv(files.evidence_csv)
    assert set(evidence["verdict"]) <= {BETTER, WORSE, SAME, "reference", "best"}
    assert evidence.filter(pl.col("vs") == "highest").height == 2
    assert files.html is not None and files.html.stat().st_size > 10_000


def test_the_report_command_takes_several_files_and_the_new_options(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from tsfreq.cli import app

    results, _ = planted(tmp_path)
    out = tmp_path / "report"
    done = CliRunner().invoke(app, ["report", str(results), str(tmp_path), "--to", str(out), "--resamples", "300",
                                    "--bootstrap-seed", "3", "--compare", "paper", "--html", "--json"])
    assert done.exit_code == 0, done.output
    record = json.loads(done.output)
    assert record["evidence_csv"].endswith("evidence.csv") and record["html"].endswith("report.html")
    assert pl.read_csv(out / "evidence.csv")["resamples"].unique().to_list() == [300]
    bad = CliRunner().invoke(app, ["report", str(results), "--to", str(out), "--compare", "nope"])
    assert bad.exit_code == 2 and "--compare" in bad.output


def test_the_report_of_a_results_file_in_object_storage_reads_its_per_anchor_files(tmp_path: Path) -> None:
    fsspec = pytest.importorskip("fsspec")
    from typer.testing import CliRunner

    from tsfreq.cli import app

    fs = fsspec.filesystem("memory")
    try:
        url = Path("memory://bucket/evidence/results.parquet")
        rng = np.random.default_rng(0)
        make_results(url, {(hz, s): rng.gamma(3.0, 0.4, 20) * (1 + hz / 100) for hz in (2.0, 10.0) for s in (0, 1)},
                     _scenes(5, 4))
        assert fs.exists("/bucket/evidence/anchors/results")
        done = CliRunner().invoke(app, ["report", "memory://bucket/evidence/results.parquet", "--to",
                                        str(tmp_path / "r"), "--resamples", "100"])
        assert done.exit_code == 0, done.output
        assert pl.read_csv(tmp_path / "r" / "evidence.csv").height == 4
    finally:
        fs.store.clear()
        fs.pseudo_dirs.clear()
        fs.pseudo_dirs.append("")


def test_the_iteration_matched_table_in_the_papers_form(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    label = "6Hz x 8ep vs 10Hz x 5ep"
    runs = {(6.0, 0): rng.gamma(3.0, 0.4, 12), (10.0, 0): rng.gamma(3.0, 0.4, 12) * 1.1}
    extra = {(6.0, 0): {"pairs": f'["{label}"]', "epochs": 8.0, "steps": 480},
             (10.0, 0): {"pairs": f'["{label}"]', "epochs": 5.0, "steps": 500}}
    results = make_results(tmp_path / "results.parquet", runs, _scenes(4, 3), rows_extra=extra)
    files = write_report(results, tmp_path / "report", plots=False, resamples=50)
    table = pl.read_csv(files.iteration_csv).row(0, named=True)
    a, b = float(runs[(6.0, 0)].mean()), float(runs[(10.0, 0)].mean())
    assert (table["config"], table["vs_config"], table["updates"], table["vs_updates"]) == (
        "6 Hz x 8 ep", "10 Hz x 5 ep", 480.0, 500.0)
    assert table["ade"] == pytest.approx(a) and table["delta_ade_pct"] == pytest.approx(100 * (a - b) / b)
    text = files.markdown.read_text()
    assert "### Iteration-matched comparison (3 s)" in text and f"| **{a:.3f}** |" in text
    tex = next(p for p in files.latex if p.name == "table_iteration_matched.tex").read_text()
    assert "6 Hz $\\times$ 8 ep" in tex and f"\\textbf{{{a:.3f}}}" in tex and "\\%$" in tex
