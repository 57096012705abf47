"""Nothing outside OUT: records read back never name a path outside their folder, names never become paths.

A downloaded or shared OUT must be safe to verify: a publish journal whose ``stage`` /
``aside`` are absolute, or whose ``moves`` climb out with ``..``, is refused before anything
is touched; a contract, dataset or partition key that is not a safe name never becomes a
folder. Random path strings (hypothesis) stand for the whole class.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tsfreq.errors import ContractError, InputError, OptionError, TsfreqError
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.contracts import load_contracts
from tsfreq.manifests.layout import is_partition_path, partition_key
from tsfreq.manifests.publish import JOURNAL_NAME, check_journal, recover
from tsfreq.manifests.release_bundle import verify_release
from tsfreq.paths import SAFE_NAME, check_name, check_out_rel, inside_out
from tsfreq.timeline import timeline_dir

REPO = Path(__file__).resolve().parents[1]


def tree(folder: Path) -> dict[str, tuple[int, bytes | None]]:
    """Every entry under ``folder`` (links not followed) with its mode and a file's bytes."""
    found: dict[str, tuple[int, bytes | None]] = {}
    for base, dirs, files in os.walk(folder, followlinks=False):
        for name in [*dirs, *files]:
            path = Path(base) / name
            info = path.lstat()
            body = path.read_bytes() if path.is_file() and not path.is_symlink() else None
            found[path.relative_to(folder).as_posix()] = (info.st_mode, body)
    return found


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("built") / "out"
    build_manifests(BuildOptions("pave", [10.0], out, models=["e2edriver"]))
    return out


def arena(built: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the build and a victim folder beside it that must never change."""
    out = tmp_path / "out"
    shutil.copytree(built, out)
    victim = tmp_path / "victim"
    (victim / "keep").mkdir(parents=True)
    (victim / "keep" / "file.txt").write_text("precious")
    return out, victim


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "tsfreq", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=300)


# ---------------------------------------------------------------------------- the journal


@pytest.mark.parametrize("key", ["stage", "aside"])
def test_a_journal_with_an_absolute_stage_or_aside_is_refused_and_nothing_is_deleted(
        built: Path, tmp_path: Path, key: str) -> None:
    out, victim = arena(built, tmp_path)
    journal = {"pid": 1, "stage": ".tsfreq-staging-abc", "aside": ".tsfreq-aside-abc", "moves": [], "removes": []}
    journal[key] = str(victim)
    (out / JOURNAL_NAME).write_text(json.dumps(journal))
    before_victim, before_out = tree(victim), tree(out)
    result = cli("verify", str(out), cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert "field " + key in result.stderr and "Traceback" not in result.stderr
    assert tree(victim) == before_victim
    assert tree(out) == before_out


def test_a_journal_whose_moves_climb_out_moves_nothing_in(built: Path, tmp_path: Path) -> None:
    out, victim = arena(built, tmp_path)
    (out / ".tsfreq-aside-abc").mkdir()
    journal = {"pid": 1, "stage": ".tsfreq-staging-abc", "aside": ".tsfreq-aside-abc",
               "moves": ["../victim/keep"], "removes": []}
    (out / JOURNAL_NAME).write_text(json.dumps(journal))
    before = tree(victim)
    with pytest.raises(InputError, match="field moves"):
        recover(out)
    assert tree(victim) == before
    assert (out / JOURNAL_NAME).is_file()  # refused: left for a person, nothing touched


def test_a_journal_item_through_a_link_in_out_is_refused(built: Path, tmp_path: Path) -> None:
    out, victim = arena(built, tmp_path)
    (out / "dataset=evil").symlink_to(victim)
    journal = {"pid": 1, "stage": ".tsfreq-staging-abc", "aside": ".tsfreq-aside-abc",
               "moves": ["dataset=evil/keep"], "removes": []}
    with pytest.raises(InputError, match="outside"):
        check_journal(out, journal)
    assert tree(victim)["keep/file.txt"][1] == b"precious"


def test_a_link_named_like_a_leftover_is_not_followed(built: Path, tmp_path: Path) -> None:
    out, victim = arena(built, tmp_path)
    (out / ".tsfreq-staging-x").symlink_to(victim)
    before = tree(victim)
    recover(out)
    assert tree(victim) == before


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(
    st.text(max_size=40),
    st.lists(st.sampled_from(["..", ".", "", "/", "a", "dataset=x", "~", "\\", "\0", "..a", "a b", "C:"]),
             min_size=1, max_size=6).map("/".join),
    st.builds(lambda s: "/" + s, st.text(max_size=20)),
    st.integers(), st.none(), st.lists(st.text(max_size=3), max_size=2),
))
def test_every_journal_path_that_would_leave_out_is_refused(tmp_path: Path, rel: object) -> None:
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    journal = {"stage": ".tsfreq-staging-a", "aside": ".tsfreq-aside-a", "moves": [rel], "removes": []}
    try:
        check_journal(out, journal)
    except InputError:
        return
    assert isinstance(rel, str)
    for base in (out, out / ".tsfreq-staging-a", out / ".tsfreq-aside-a"):
        resolved = os.path.normpath(os.path.join(base, rel))
        assert resolved.startswith(str(base) + "/"), rel
    assert ".." not in rel.split("/") and not rel.startswith("/") and "\0" not in rel


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=30))
def test_random_stage_names_are_refused_unless_tsfreqs_own(name: str) -> None:
    out = Path("/nonexistent-out-for-the-test")
    journal = {"stage": name, "aside": ".tsfreq-aside-a", "moves": [], "removes": []}
    try:
        check_journal(out, journal)
    except InputError:
        return
    assert name.startswith(".tsfreq-staging-") and "/" not in name and ".." not in name


# ---------------------------------------------------------------------------- names


def test_a_contract_named_with_dots_and_slashes_writes_nothing_outside_out(tmp_path: Path) -> None:
    contracts = tmp_path / "contracts.toml"
    contracts.write_text('["x/../../somewhere"]\nextends = "e2edriver"\n')
    work = tmp_path / "work"
    work.mkdir()
    result = cli("build-manifest", "-d", "pave", "--hz", "10", "-m", "x/../../somewhere", "--contracts",
                 str(contracts), "--out", str(work / "out"), "--quiet", cwd=work)
    assert result.returncode == 2, result.stderr
    assert "not a safe name" in result.stderr and "Traceback" not in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["contracts.toml", "work"]
    assert not (work / "out").exists() or not any((work / "out").rglob("*.parquet"))


def test_load_contracts_refuses_unsafe_names(tmp_path: Path) -> None:
    for name in ("../up", "a/b", ".hidden", "-dash", "a b"):
        contracts = tmp_path / "c.toml"
        contracts.write_text(f'[{json.dumps(name)}]\nextends = "e2edriver"\n')
        with pytest.raises(ContractError, match="not a safe name"):
            load_contracts(contracts)


@settings(max_examples=400, deadline=None)
@given(st.one_of(st.text(max_size=40), st.from_regex(r"[a-z.\/]{0,12}", fullmatch=True)))
def test_any_name_that_passes_is_one_plain_path_component(name: str) -> None:
    try:
        check_name(name, "dataset")
    except OptionError:
        assert not SAFE_NAME.match(name)
        return
    assert "/" not in name and "\\" not in name and "\0" not in name and name not in (".", "..")
    assert not name.startswith((".", "-")) and len(name) <= 128 and name == name.strip()
    base = Path("/base")
    assert (base / name).parent == base and os.path.normpath(base / name) == str(base / name)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=30), st.sampled_from(["dataset", "model", "split", "hz"]))
def test_partition_keys_and_timeline_folders_never_leave_out(value: str, key: str) -> None:
    keys = {"dataset": "pave", "model": "e2edriver", "split": "train", "hz": "10", key: value}
    try:
        rel = partition_key(**keys).path
    except OptionError:
        assert not SAFE_NAME.match(value)
        with pytest.raises(TsfreqError):
            timeline_dir(Path("/out"), value)
        return
    assert is_partition_path(rel)
    assert os.path.normpath(f"/out/{rel}").startswith("/out/dataset=")
    assert timeline_dir(Path("/out"), keys["dataset"]).parent == Path("/out/timeline")


def test_a_release_naming_a_dataset_outside_out_fails_without_reading_it(built: Path, tmp_path: Path) -> None:
    out, victim = arena(built, tmp_path)
    (victim / "timeline.parquet").write_bytes((out / "timeline/dataset=pave/timeline.parquet").read_bytes())
    release = json.loads((out / "release.json").read_text())
    release["datasets"]["../../victim"] = release["datasets"]["pave"]
    (out / "release.json").write_text(json.dumps(release))
    before = tree(victim)
    try:
        report = verify_release(out)
    except InputError as exc:
        assert "dataset" in str(exc)
    else:
        assert not report.ok
        assert any("../../victim" in f for f in report.failures)
    assert tree(victim) == before


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=60))
def test_record_paths_that_pass_stay_inside(rel: str) -> None:
    try:
        check_out_rel(rel, "record")
    except InputError:
        return
    assert os.path.normpath(os.path.join("/out", rel)).startswith("/out/")
    assert ".." not in rel.split("/") and "" not in rel.split("/")


def test_inside_out_refuses_a_symlinked_parent(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (out / "dataset=x").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(InputError, match="outside"):
        inside_out(out, "dataset=x/model=y", "record")
    assert inside_out(out, "dataset=y/model=y", "record") == out / "dataset=y/model=y"
