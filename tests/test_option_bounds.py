"""Options bounded where a value would mislabel or overwrite a partition, or exhaust memory."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from tsfreq.cli import app
from tsfreq.errors import ContractError, OptionError
from tsfreq.manifests.builder import BuildOptions, build_manifests
from tsfreq.manifests.contracts import load_contracts


@pytest.mark.parametrize(("hz", "words"), [
    ([1e-300], "outside"), ([1e9], "outside"), ([2.0, 2.0000000001], "name the same partition"),
])
def test_frequencies_that_cannot_name_their_own_partition_are_refused(tmp_path: Path, hz: list[float],
                                                                       words: str) -> None:
    with pytest.raises(OptionError, match=words):
        build_manifests(BuildOptions("pave", hz, tmp_path / "out", models=["e2edriver"]))
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.parquet"))


@pytest.mark.parametrize("spec", [
    "context_offsets_s = [0.0, 1e300]", "context_offsets_s = [-1e6]", "history_step_s = 1e300",
    "future_step_s = 100.0\nfuture_steps = 1000",
])
def test_contract_spans_are_bounded(tmp_path: Path, spec: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(f'[far]\nextends = "e2edriver"\n{spec}\n')
    with pytest.raises(ContractError, match="far"):
        load_contracts(path)


def test_query_max_rows_must_not_be_negative(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["query", str(tmp_path), "select 1", "--max-rows", "-1"])
    assert result.exit_code == 2
    assert "--max-rows" in result.output
