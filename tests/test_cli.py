"""The command line as a user meets it: exit codes, messages and no partial output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tsfreq.cli import app

runner = CliRunner()


def invoke(*args: str):  # type: ignore[no-untyped-def]
    return runner.invoke(app, list(args))


def test_build_manifest_then_verify(tmp_path: Path) -> None:
    out = tmp_path / "m"
    result = invoke("build-manifest", "--dataset", "pave", "--hz", "4,8", "--model", "e2edriver", "--out", str(out))
    assert result.exit_code == 0, result.output
    assert (out / "dataset=pave/model=e2edriver/split=train/hz=4/manifest.parquet").is_file()
    assert (out / "dataset=pave/model=e2edriver/split=val/hz=8/_manifest.json").is_file()
    assert invoke("verify", str(out)).exit_code == 0
    as_json = invoke("verify", str(out), "--json")
    assert json.loads(as_json.stdout)["ok"] is True


def test_verify_mismatch_exits_1_naming_the_partition(tmp_path: Path) -> None:
    out = tmp_path / "m"
    assert invoke("build-manifest", "-d", "pave", "--hz", "4", "-m", "autovla", "--out", str(out)).exit_code == 0
    victim = out / "dataset=pave/model=autovla/split=train/hz=4/manifest.parquet"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    result = invoke("verify", str(out))
    assert result.exit_code == 1
    assert "model=autovla/split=train/hz=4" in result.output


@pytest.mark.parametrize(
    "args,message",
    [
        (["--hz", "0"], "not a positive frequency"),
        (["--hz", "50"], "above the native camera rate"),
        (["--dataset", "kitti"], "unknown dataset"),
        (["--model", "nope"], "unknown contract"),
        (["--root", "/nonexistent/pave"], "dataset root not found"),
    ],
)
def test_bad_input_exits_2_with_a_clear_message_and_writes_nothing(
    tmp_path: Path, args: list[str], message: str
) -> None:
    out = tmp_path / "m"
    base = {"--dataset": "pave", "--hz": "4"}
    for key, value in zip(args[::2], args[1::2], strict=True):
        base[key] = value
    flat = [item for pair in base.items() for item in pair] + [a for a in args if a not in base and a not in base.values()]
    result = invoke("build-manifest", *flat, "--out", str(out))
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not out.exists() or not [p for p in out.rglob("*.parquet")]


def test_malformed_data_json_names_file_and_record(tmp_path: Path, pave_root: Path) -> None:
    root = tmp_path / "bad"
    root.mkdir()
    records = json.loads((pave_root / "data.json").read_bytes())[:5]
    records[3]["trajectory"] = [{"timestamp": 1}]
    (root / "data.json").write_text(json.dumps(records))
    result = invoke("build-manifest", "-d", "pave", "--root", str(root), "--hz", "2", "--out", str(tmp_path / "m"))
    assert result.exit_code == 2
    assert "data.json record 3" in result.output
    assert not (tmp_path / "m").exists() or not list((tmp_path / "m").rglob("*.parquet"))


def test_verify_of_a_missing_folder_is_exit_2(tmp_path: Path) -> None:
    result = invoke("verify", str(tmp_path / "none"))
    assert result.exit_code == 2 and "not found" in result.output


def test_sample_data_writes_the_native_layout(tmp_path: Path) -> None:
    result = invoke("sample-data", "--dataset", "pave", "--out", str(tmp_path / "s"))
    assert result.exit_code == 0, result.output
    assert (tmp_path / "s" / "PAVE_sample" / "data.json").is_file()
    assert len(list((tmp_path / "s" / "PAVE_sample" / "images").iterdir())) > 1000


def test_index_writes_a_timeline(tmp_path: Path) -> None:
    result = invoke("index", "--dataset", "pave", "--out", str(tmp_path), "--json")
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout)
    assert record["scenes"] == 5 and record["frames"] > 700
    assert (tmp_path / "timeline/dataset=pave/timeline.parquet").is_file()


def test_python_dash_m_runs_the_cli() -> None:
    done = subprocess.run([sys.executable, "-m", "tsfreq", "contracts", "--json"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert set(json.loads(done.stdout)) >= {"e2edriver", "bev-e2edriver", "tiny-ssr", "autovla"}


def test_contract_overrides_from_toml(tmp_path: Path) -> None:
    from tsfreq.errors import ContractError
    from tsfreq.manifests.contracts import load_contracts

    path = tmp_path / "c.toml"
    path.write_text('[e2edriver]\nfuture_steps = 12\n[short]\nextends = "autovla"\nfuture_steps = 4\n')
    contracts = load_contracts(path)
    assert contracts["e2edriver"].future_steps == 12 and contracts["short"].cameras == ("front", "front_left", "front_right")
    path.write_text("[e2edriver]\nfuture_steps = 'x'\n")
    with pytest.raises(ContractError, match="future_steps must be an integer"):
        load_contracts(path)


def test_verify_accepts_a_release_bundle(tmp_path: Path) -> None:
    out = tmp_path / "m"
    assert invoke("build-manifest", "-d", "pave", "--hz", "4", "-m", "autovla", "--out", str(out)).exit_code == 0
    bundle = tmp_path / "release.tar.gz"
    made = invoke("release", str(out), "--to", str(bundle))
    assert made.exit_code == 0, made.output
    result = invoke("verify", str(bundle))
    assert result.exit_code == 0, result.output


def test_adapter_options_parse_numbers_booleans_and_strings() -> None:
    from tsfreq.cli import parse_adapter_options
    from tsfreq.errors import OptionError

    assert parse_adapter_options(["version=mini", "command_horizon_s=3", "x=0.5", "flag=true"]) == {
        "version": "mini", "command_horizon_s": 3, "x": 0.5, "flag": True,
    }
    with pytest.raises(OptionError, match="KEY=VALUE"):
        parse_adapter_options(["novalue"])


def test_option_reaches_the_adapter(tmp_path: Path) -> None:
    result = invoke("index", "--dataset", "pave", "--out", str(tmp_path), "--option", "gap_s=0.05", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["scenes"] > 5
