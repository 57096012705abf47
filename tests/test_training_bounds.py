"""Sweep configs and toy options are typed and bounded like the build options.

Values that would fail later (``lr_mult = "abc"``), be silently rounded (``batch_size =
1.5``, ``steps = 1.5``), silently ignored (``--m-per-px 0``) or mislabel a run (toy ``--hz
50`` on 10 Hz scenarios) are refused by name before any work.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("torch")

from tsfreq.errors import OptionError
from tsfreq.training.harness import parse_config
from tsfreq.training.toy.raster import RasterSpec
from tsfreq.training.toy.study import ToyOptions

BASE: dict[str, Any] = {"hz": [2, 10], "seeds": [0], "dataset": [{"name": "pave"}],
                        "model": [{"name": "e2edriver"}]}


def config(**changes: Any) -> dict[str, Any]:
    data = {**BASE, **{k: v for k, v in changes.items() if k != "protocol"}}
    if "protocol" in changes:
        data["protocol"] = changes["protocol"]
    return data


@pytest.mark.parametrize(("protocol", "field"), [
    ({"weight_decay": -0.1}, "protocol.weight_decay"),
    ({"param_groups": [{"match": "*", "lr_mult": "abc"}]}, "protocol.param_groups.0.lr_mult"),
    ({"batch_size": 1.5}, "protocol.batch_size"),
    ({"steps": 1.5}, "protocol.steps"),
    ({"epochs": float("inf")}, "protocol.epochs"),
    ({"lr": float("nan")}, "protocol.lr"),
    ({"grad_clip": -1}, "protocol.grad_clip"),
    ({"batch_size": True}, "protocol.batch_size"),
    ({"max_loss": 0}, "protocol.max_loss"),
])
def test_bad_protocol_values_are_named(tmp_path: Path, protocol: dict[str, Any], field: str) -> None:
    with pytest.raises(OptionError, match=f"field {field}: expected"):
        parse_config(config(protocol=protocol), tmp_path, tmp_path / "sweep.toml")


@pytest.mark.parametrize(("changes", "words"), [
    ({"seeds": [-1]}, "seeds"), ({"seeds": [1.5]}, "seeds"), ({"device": "mps"}, "device"),
    ({"hz": [float("inf")]}, "hz"), ({"hz": [True]}, "hz"), ({"device": "cuda:x"}, "device"),
])
def test_bad_top_level_values_are_named(tmp_path: Path, changes: dict[str, Any], words: str) -> None:
    with pytest.raises(OptionError, match=words):
        parse_config(config(**changes), tmp_path)


def test_a_good_config_still_parses(tmp_path: Path) -> None:
    parsed = parse_config(config(protocol={"lr": 1e-2, "batch_size": 16, "epochs": 2, "weight_decay": 0.01,
                                           "param_groups": [{"match": "head.*", "lr_mult": 0.1}]},
                                 device="cuda:1"), tmp_path)
    assert parsed.protocol.batch_size == 16 and parsed.device == "cuda:1"


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["lr", "weight_decay", "batch_size", "epochs", "steps", "grad_clip", "accumulate",
                        "warmup_steps", "max_loss", "eval_every"]),
       st.one_of(st.booleans(), st.integers(), st.floats(), st.text(max_size=5),  # TOML has no null
                 st.lists(st.integers(), max_size=2)))
def test_any_protocol_value_is_accepted_typed_or_refused_by_name(key: str, value: Any) -> None:
    try:
        parsed = parse_config(config(protocol={key: value}), Path("/tmp"))
    except OptionError as exc:
        assert key in str(exc)
        return
    got = getattr(parsed.protocol, key)
    assert type(got) in (int, float) and got == value and not isinstance(value, bool)


@pytest.mark.parametrize(("changes", "words"), [
    ({"threads": 0}, "threads"), ({"noise": float("nan")}, "noise"), ({"widths": (0,)}, "widths"),
    ({"widths": (-16,)}, "widths"), ({"hz": (50.0,)}, "native 10 Hz"), ({"hz": (0.0,)}, "hz"),
    ({"seeds": (-1,)}, "seeds"), ({"raster": RasterSpec(size=32, m_per_px=0.0, ego_row=24)}, "m_per_px"),
    ({"epochs": float("inf")}, "epochs"), ({"device": "mps"}, "device"), ({"val_hz": 20.0}, "val_hz"),
])
def test_bad_toy_options_are_refused(tmp_path: Path, changes: dict[str, Any], words: str) -> None:
    with pytest.raises(OptionError, match=words):
        ToyOptions(out=tmp_path, **changes)


def test_toy_m_per_px_zero_on_the_command_line_is_refused_not_ignored(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from tsfreq.cli import app

    result = CliRunner().invoke(app, ["toy", "--quick", "--m-per-px", "0", "--out", str(tmp_path / "t")])
    assert result.exit_code == 2, result.output
    assert "m_per_px" in result.output
    assert not (tmp_path / "t").exists()
