"""The toy study: Scenario reader vs generator, rasteriser geometry, model sizes, a sweep on the real scenario."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest

torch = pytest.importorskip("torch")

from tsfreq.errors import InputError, OptionError  # noqa: E402
from tsfreq.training.harness.config import TrainProtocol  # noqa: E402
from tsfreq.training.toy.model import ToyBEVNet, parameter_count  # noqa: E402
from tsfreq.training.toy.motion import motion_statistics, statistics_table  # noqa: E402
from tsfreq.training.toy.raster import CHANNELS, MapSegments, RasterSpec, RenderNoise, rasterise  # noqa: E402
from tsfreq.training.toy.scenario import MapFeature, Scenario, Track, read_scenarios  # noqa: E402
from tsfreq.training.toy.study import (  # noqa: E402
    TOY_HZ,
    ToyOptions,
    WidthCurve,
    config_options,
    decode_bev,
    encode_bev,
    load_scenarios,
    plans,
    prepare,
    quick_options,
    run_protocol,
    run_toy,
    sequences,
    toy_verdict,
    width_curves,
)
from tsfreq.training.toy.synthetic import CURRENT, VEHICLE, generate_scenario, generate_shard  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL_SCENARIO = SHARED / "data" / "waymo" / "motion_data_one_scenario.tfrecord"


def test_the_reader_round_trips_generated_scenarios(tmp_path: Path) -> None:
    path = generate_shard(tmp_path / "s.tfrecord", 3, seed=5)
    read = list(read_scenarios(path))
    assert len(read) == 3
    for got, seed in zip(read, range(5, 8), strict=True):
        want = generate_scenario(seed)
        assert got.scenario_id == want.scenario_id and got.sdc_track_index == 0 and got.current_time_index == 10
        np.testing.assert_array_equal(got.timestamps, want.timestamps)
        assert [t.id for t in got.tracks] == [t.id for t in want.tracks]
        for a, b in zip(got.tracks, want.tracks, strict=True):
            assert a.object_type == b.object_type
            np.testing.assert_array_equal(a.valid, b.valid)
            np.testing.assert_array_equal(a.states[:, :3], b.states[:, :3])  # doubles: exact
            np.testing.assert_allclose(a.states[:, 3:], b.states[:, 3:], rtol=1e-6, atol=1e-5)  # floats
        assert [(f.id, f.kind, f.type) for f in got.map_features] == [(f.id, f.kind, f.type) for f in want.map_features]
        for fa, fb in zip(got.map_features, want.map_features, strict=True):
            np.testing.assert_array_equal(fa.points, fb.points)


def test_generated_scenarios_have_plausible_kinematics() -> None:
    for seed in range(3):
        s = generate_scenario(seed)
        assert len(s.timestamps) == 91 and 0.09 < np.diff(s.timestamps).mean() < 0.11
        assert s.tracks[0].valid[:CURRENT + 31].all()  # the SDC is an ego over the whole anchor window
        assert {"lane", "road_line", "road_edge"} <= {f.kind for f in s.map_features}
        for track in s.tracks:
            xy = track.states[track.valid, :2]
            if len(xy) > 2:
                speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.1
                assert speed.max() < 25.0


def test_the_generator_varies_maps_and_has_turns_stops_and_followers() -> None:
    scenarios = [generate_scenario(seed) for seed in range(12)]
    kinds = {("crosswalk" in {f.kind for f in s.map_features},
              sum(f.kind == "road_edge" for f in s.map_features)) for s in scenarios}
    assert len(kinds) >= 3  # roads, junctions with and without stop control
    turns = stops = 0
    for s in scenarios:
        for track in s.tracks:
            if track.object_type != VEHICLE or track.valid.sum() < 30:
                continue
            v = np.hypot(*track.states[track.valid, 7:9].T)
            heading = np.unwrap(track.states[track.valid, 6])
            turns += abs(heading[-1] - heading[0]) > 1.0
            stops += bool(v.max() > 3.0 and (v < 0.3).any())
    assert turns >= 5 and stops >= 5
    with pytest.raises(ValueError, match="map kind"):
        generate_scenario(0, kind="roundabout")


def test_the_generator_statistics_table_is_reproducible_from_a_seed() -> None:
    def table(first: int) -> str:
        return statistics_table({"synthetic": motion_statistics(generate_scenario(s) for s in range(first, first + 3))})

    assert table(7) == table(7)
    assert table(7) != table(8)
    assert table(7).count("\n") == 2 + 11 and "standing share" in table(7)


def _box_scenario() -> Scenario:
    states = np.zeros((2, 9))
    states[:, 3:5] = (1.0, 1.0)
    ego = states.copy()
    ego[:, 6] = np.pi / 2  # heading north: ego x is world +y
    ahead, left = states.copy(), states.copy()
    ahead[:, 0:2] = (0.0, 10.0)  # 10 m in front of the ego
    left[:, 0:2] = (-6.0, 0.0)  # 6 m to its left
    valid = np.ones(2, dtype=bool)
    lane = MapFeature(1, "lane", np.array([[4.0, -100.0, 0.0], [4.0, 100.0, 0.0]]))  # 4 m to the ego's right
    return Scenario("boxes", np.array([0.0, 0.1]),
                    [Track(1, 1, ego, valid), Track(2, 1, ahead, valid), Track(3, 1, left, valid)], [lane])


def test_the_rasteriser_puts_agents_and_lanes_where_expected() -> None:
    scenario = _box_scenario()
    spec = RasterSpec(size=64, m_per_px=1.0, ego_row=48)
    image = rasterise(scenario, MapSegments(scenario), 0, (0.0, 0.0, np.pi / 2), spec)
    agents = image[CHANNELS.index("agents")]
    assert agents[48, 32] == 1.0  # the ego
    assert agents[48 - 10, 32] == 1.0  # 10 m ahead: 10 rows up
    assert agents[48, 32 - 6] == 1.0  # 6 m left: 6 columns left
    assert agents.sum() <= 3 * 4  # 1 m boxes cover at most 2 x 2 pixels each
    lanes = image[CHANNELS.index("lanes")]
    assert lanes[:, 32 + 4].all() and lanes.sum() == 64  # a full-height line 4 columns right


def test_render_noise_is_reproducible_and_moves_the_whole_world() -> None:
    scenario = _box_scenario()
    seg, pose = MapSegments(scenario), (0.0, 0.0, np.pi / 2)
    noise = RenderNoise(background=0.0, jitter_m=3.0, jitter_rad=0.0)
    a = rasterise(scenario, seg, 0, pose, noise=noise, rng=np.random.default_rng(1))
    b = rasterise(scenario, seg, 0, pose, noise=noise, rng=np.random.default_rng(1))
    clean = rasterise(scenario, seg, 0, pose)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, clean) and a.sum() == pytest.approx(clean.sum(), abs=8)
    noisy = rasterise(scenario, seg, 0, pose, noise=RenderNoise.at_level(1.0), rng=np.random.default_rng(2))
    assert 0.4 < float(noisy.std()) < 0.7


def test_model_widths_have_the_studys_parameter_counts() -> None:
    counts = {w: parameter_count(w) for w in (16, 48, 64)}
    assert counts == {16: 292_428, 48: 2_582_124, 64: 4_579_452}  # ~0.3 M, 2.6 M, 4.7 M
    assert {w: parameter_count(w, stem_stride=2) for w in (16, 48, 64)} == {16: 290_892, 48: 2_577_516,
                                                                            64: 4_573_308}
    for size in (32, 64, 128):  # pooled to 2 x 2: the raster size does not change the count
        out = ToyBEVNet(16)({"bev": torch.zeros(1, 6, size, size), "history": torch.zeros(1, 11, 4)})
        assert out["trajectory"].shape == (1, 30, 2)


def test_the_default_raster_shows_a_car_as_several_pixels() -> None:
    spec = ToyOptions(out=Path(".")).raster
    assert spec.size == 64 and spec.m_per_px == 1.0  # a 4.8 x 2.1 m car covers about 5 x 2 pixels
    scenario = _box_scenario()
    scenario.tracks[1].states[:, 3:5] = (4.8, 2.1)
    image = rasterise(scenario, MapSegments(scenario), 0, (0.0, 0.0, np.pi / 2), spec)
    ahead = image[CHANNELS.index("agents"), 30:46, 24:40]  # around 10 m ahead of the ego
    assert ahead.sum() >= 8


def test_stored_rasters_round_trip_within_quantisation() -> None:
    image = np.random.default_rng(0).normal(0.5, 0.5, (6, 8, 8)).astype(np.float32)
    back = decode_bev(torch.from_numpy(encode_bev(image))).numpy()
    inside = (image > -2) & (image < 3)
    assert np.abs(back - image)[inside].max() <= 0.011


def _small(tmp_path: Path, **changes: object) -> ToyOptions:
    return replace(quick_options(tmp_path), **{"synthetic_count": 8, "max_egos": 2, **changes})  # type: ignore[arg-type]


def test_sampling_keeps_anchors_every_one_over_f_seconds(tmp_path: Path) -> None:
    options = _small(tmp_path, hz=(2.0, 5.0, 10.0))
    data = prepare(options)
    for hz in (2.0, 5.0, 10.0):
        steps: dict[int, list[int]] = {}
        for s, step in data.train[hz]:
            steps.setdefault(s, []).append(step)
        gaps = {g for v in steps.values() for g in np.diff(v)}
        assert gaps == {round(10 / hz)}
    assert set(data.train[2.0]) <= set(data.train[10.0])  # a kept anchor is kept at every frequency it falls on
    assert all(data.dropped[hz] > 0 for hz in (2.0, 5.0, 10.0))  # anchors without history or future are dropped
    assert data.run_data(10.0, options.future_steps).train_dropped == data.dropped[10.0]


def test_no_scenario_is_in_two_splits(tmp_path: Path) -> None:
    options = _small(tmp_path, synthetic_count=10, max_egos=3, holdout_fraction=0.2)
    data = prepare(options)
    seqs = sequences(load_scenarios(options)[0], options)
    by_split: dict[str, set[str]] = {}
    for seq in seqs:
        by_split.setdefault(seq.split, set()).add(seq.scenario.scenario_id)
        assert seq.split == data.scenario_splits[seq.scenario.scenario_id]
    assert set(by_split) == {"train", "holdout", "val"}
    assert not by_split["train"] & by_split["val"] and not by_split["train"] & by_split["holdout"]
    assert not by_split["holdout"] & by_split["val"]
    # several egos per scenario, and every anchor's images come from its own scenario: a val scenario's
    # vehicles are never egos of, nor agents in, a train image
    assert any(sum(s.scenario.scenario_id == sid for s in seqs) > 1 for sid in by_split["train"])
    train_ids = {seqs[k].scenario.scenario_id for anchors in data.train.values() for k, _ in anchors}
    val_ids = {seqs[k].scenario.scenario_id for k, _ in data.val}
    assert train_ids <= by_split["train"] and val_ids <= by_split["val"] and not train_ids & val_ids
    assert {seqs[k].scenario.scenario_id for k, _ in data.holdout} <= by_split["holdout"]


def test_repeated_scenario_ids_are_refused(tmp_path: Path) -> None:
    a = generate_shard(tmp_path / "a.tfrecord", 2, seed=0)
    b = generate_shard(tmp_path / "b.tfrecord", 1, seed=1)
    with pytest.raises(InputError, match=r"b\.tfrecord: record 0: scenario_id 'synthetic-00001' repeats"):
        load_scenarios(replace(quick_options(tmp_path), scenarios=(a, b)))


@pytest.mark.skipif(not REAL_SCENARIO.is_file(), reason="../shared/data/waymo is not available")
def test_the_toy_sweep_runs_on_the_real_scenario(tmp_path: Path) -> None:
    scenario = next(read_scenarios(REAL_SCENARIO))  # val at 2 Hz here only to keep the test short
    assert len(scenario.tracks) == 83 and len(scenario.timestamps) == 91
    other = generate_shard(tmp_path / "synthetic.tfrecord", 1, seed=3)  # the split is by scenario: two at least
    options = replace(quick_options(tmp_path), scenarios=(REAL_SCENARIO, other), widths=(16,), hz=(2.0, 5.0),
                      val_hz=2.0, max_egos=4, reference=(REAL_SCENARIO,), schedule="steps",
                      protocol=TrainProtocol(lr=1e-3, batch_size=32, steps=4))
    _, data = run_toy(options, show_progress=False)
    assert data.dataset == "waymo-motion" and data.scenarios == {"train": 1, "holdout": 0, "val": 1, "total": 2}
    results = pl.read_parquet(tmp_path / "results.parquet").filter(pl.col("schedule") != "baseline")
    assert results.height == 2 and results["ade_3s"].is_finite().all()
    assert results["ade_5s"].is_null().all()  # the toy's future is 3 s
    best = pl.read_csv(tmp_path / "report" / "best.csv")
    assert best["model"].to_list() == ["toy-bev@w16"]
    report = (tmp_path / "report" / "report.md").read_text()
    assert "motion_data_one_scenario.tfrecord (reference)" in report and "split by scenario" in report
    again, _ = run_toy(options, show_progress=False)
    assert again.ran == [] and len(again.skipped) == 2


def test_the_default_study_sweeps_the_studys_frequencies(tmp_path: Path) -> None:
    options = ToyOptions(out=tmp_path)
    assert options.hz == TOY_HZ == (2.0, 4.0, 6.0, 7.0, 8.0, 9.0, 10.0) and options.widths == (16, 48, 64)


@pytest.mark.skipif(not REAL_SCENARIO.is_file(), reason="../shared/data/waymo is not available")
def test_synthetic_scenarios_are_near_the_real_scenarios_motion_statistics() -> None:
    real = motion_statistics(read_scenarios(REAL_SCENARIO))
    synthetic = motion_statistics(generate_scenario(seed) for seed in range(8))
    assert 0.5 * real["moving_vehicles"] < synthetic["moving_vehicles"] < 1.2 * real["moving_vehicles"]
    for key, tolerance in (("speed_p50", 3.0), ("speed_p90", 4.0), ("accel_p10", 0.8), ("accel_p90", 0.5),
                           ("curvature_p90", 0.006), ("turning_share", 0.1)):
        assert abs(synthetic[key] - real[key]) < tolerance, (key, synthetic[key], real[key])


def test_the_plain_head_has_no_residual() -> None:
    assert ToyBEVNet(16).residual is False and ToyOptions(out=Path(".")).residual is False
    model = ToyBEVNet(16, future_steps=3)
    last = model.head[-1]
    assert isinstance(last, torch.nn.Linear)
    assert float(last.weight.detach().abs().sum()) > 0  # not zero-initialised
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    history = torch.zeros(2, 11, 4)
    history[:, -1, 2:4] = 10.0
    with torch.no_grad():
        out = model({"bev": torch.randn(2, 6, 32, 32), "history": history})["trajectory"]
    assert float(out.abs().max()) == 0.0  # a zero head predicts zero, not constant velocity
    data_plans = plans(ToyOptions(out=Path("."), widths=(16,), hz=(2.0,), seeds=(0,)), _FakeData())  # type: ignore[arg-type]
    assert data_plans[0].model.resolved_params()["residual"] is False


class _FakeData:
    dataset = "fake"


def test_an_untrained_residual_model_is_constant_velocity() -> None:
    model = ToyBEVNet(16, future_steps=3, residual=True)
    history = torch.zeros(2, 11, 4)
    history[:, -1, 2:4] = torch.tensor([[10.0, 0.0], [0.0, -2.0]])
    out = model({"bev": torch.randn(2, 6, 32, 32), "history": history})["trajectory"]
    torch.testing.assert_close(out[0], torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]))
    torch.testing.assert_close(out[1], torch.tensor([[0.0, -0.2], [0.0, -0.4], [0.0, -0.6]]))
    assert parameter_count(16, residual=True) == parameter_count(16)


def test_the_step_schedule_gives_every_frequency_the_same_updates_and_epochs_do_not(tmp_path: Path) -> None:
    options = _small(tmp_path, schedule="steps")
    data = prepare(options)
    steps = {p.hz: p.steps for p in plans(options, data)}
    assert set(steps.values()) == {options.protocol.steps}
    epochs = replace(options, schedule="epochs", epochs=2.0)
    assert run_protocol(epochs).steps is None
    assert {p.epochs for p in plans(epochs, data)} == {2.0}
    assert ToyOptions(out=tmp_path).schedule == "epochs"  # the paper's protocol is the default


def test_the_epochs_schedule_never_stops_early_unless_asked(tmp_path: Path) -> None:
    # a protocol that asks for early stopping every update with no patience: ignored unless early_stopping
    eager = replace(quick_options(tmp_path).protocol, early_stopping=1, eval_every=1)
    options = _small(tmp_path, widths=(16,), hz=(10.0,), schedule="epochs", epochs=1.0, protocol=eager,
                     holdout_fraction=0.25)
    assert run_protocol(options).early_stopping == 0 and run_protocol(options).eval_every == 0
    for schedule in ("epochs", "steps"):
        assert run_protocol(replace(options, schedule=schedule)).early_stopping == 0
    _, data = run_toy(options, show_progress=False, report=False)
    row = pl.read_parquet(tmp_path / "results.parquet").filter(pl.col("schedule") == "epochs").row(0, named=True)
    assert row["steps"] == -(-len(data.train[10.0]) // options.protocol.batch_size)  # the whole epoch
    assert row["best_step"] is None and not row["diverged"]
    asked = replace(options, early_stopping=True)
    assert run_protocol(asked).early_stopping == 1 and run_protocol(asked).eval_every == 1
    with pytest.raises(OptionError, match="early stopping needs holdout"):
        replace(options, early_stopping=True, holdout_fraction=0.0)


def test_named_configs(tmp_path: Path) -> None:
    assert config_options("full", tmp_path) == replace(ToyOptions(out=tmp_path), threads=2)
    assert config_options("quick", tmp_path) == quick_options(tmp_path)
    assert config_options("pilot", tmp_path).synthetic_count == 24
    with pytest.raises(OptionError, match="config 'huge'"):
        config_options("huge", tmp_path)


def _curve(width: int, means: dict[float, float], std: float) -> WidthCurve:
    rows = [{"model": f"toy-bev@w{width}", "schedule": "epochs", "hz": hz, "seed": seed, "ade_3s": m + d,
             "diverged": False, "val_samples": 100, "params": width}
            for hz, m in means.items() for seed, d in enumerate((-std, 0.0, std))]
    return width_curves(pl.DataFrame(rows))[0]


def test_the_verdict_says_whether_the_papers_shift_is_reproduced() -> None:
    sharp = [_curve(16, {7.0: 1.0, 9.0: 1.5, 10.0: 1.6}, 0.01), _curve(48, {7.0: 1.5, 9.0: 1.0, 10.0: 1.5}, 0.01),
             _curve(64, {7.0: 1.6, 9.0: 1.5, 10.0: 1.0}, 0.01)]
    assert [c.best_hz for c in sharp] == [7.0, 9.0, 10.0] and all(c.resolved for c in sharp)
    assert toy_verdict(sharp).startswith("reproduced: ") and "paper's frequencies)" in toy_verdict(sharp)
    blurred = [_curve(w, {7.0: m7, 9.0: m9, 10.0: m10}, 0.3) for w, m7, m9, m10 in
               ((16, 1.0, 1.05, 1.1), (48, 1.05, 1.0, 1.05), (64, 1.1, 1.05, 1.0))]
    assert toy_verdict(blurred).startswith("reproduced only nominally") and not blurred[0].resolved
    assert blurred[0].plausible == [7.0, 9.0, 10.0]
    flat = [_curve(w, {2.0: 1.5, 10.0: 1.0}, 0.01) for w in (16, 48, 64)]
    assert toy_verdict(flat).startswith("not reproduced")
    rising = [_curve(16, {2.0: 1.0, 10.0: 1.05}, 0.3), _curve(48, {2.0: 1.05, 10.0: 1.0}, 0.3)]
    assert toy_verdict(rising).startswith("not shown")
