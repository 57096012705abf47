"""Model contracts as data: what Valid_m requires of an anchor for each model family.

A contract fixes, in absolute time relative to the anchor, which camera roles must be
present, at which context-frame offsets, which ego-history and future steps must be
covered by the trajectory, whether calibrations are required and whether a
reconstruction frame is needed, and which trajectory and ego-state fields the model
consumes (``history_fields``, ``future_fields``, ``ego_fields``): Valid_m requires exactly
those to be finite, so a dataset that ships future positions only (WOD-E2E) keeps its
anchors for models that read positions only. Defaults live in ``contracts.toml``; a
user's TOML file can override fields of a default (``[e2edriver] future_steps = 12``) or
define a new contract (``[mine] extends = "e2edriver"``). Sizes are bounded
(:data:`MAX_STEPS`, :data:`MAX_CONTEXT_OFFSETS`) so a typo cannot exhaust memory.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from tsfreq.errors import ContractError
from tsfreq.paths import check_name
from tsfreq.schema import CAMERA_ROLES, EGO_STATE_COLUMNS, TRAJECTORY_FIELDS

MAX_STEPS = 1_000
"""Most history or future steps a contract may ask for (a 1,000-step 10 Hz window is 100 s)."""
MAX_CONTEXT_OFFSETS = 64
MAX_SPAN_S = 3600.0
"""The farthest a contract may look back or ahead (offsets, history and future spans): an hour."""
"""Most context-frame offsets a contract may ask for."""
POINT_FIELDS = TRAJECTORY_FIELDS[1:]
"""Trajectory fields a contract can consume (``dt_s`` is the grid itself, always finite)."""
DEFAULT_HISTORY_FIELDS = ("x", "y", "vx", "vy", "ax", "ay")
DEFAULT_FUTURE_FIELDS = ("x", "y")

_FIELDS = {
    "description": str,
    "cameras": (str, list),
    "context_offsets_s": list,
    "history_steps": int,
    "history_step_s": float,
    "future_steps": int,
    "future_step_s": float,
    "requires_calibration": bool,
    "recon_offset_s": float,
    "history_fields": list,
    "future_fields": list,
    "ego_fields": list,
}
_OPTIONAL = ("recon_offset_s", "history_fields", "future_fields", "ego_fields")


@dataclass(frozen=True)
class Contract:
    name: str
    description: str
    cameras: tuple[str, ...] | str  # "all" or explicit canonical roles
    context_offsets_s: tuple[float, ...]
    history_steps: int
    history_step_s: float
    future_steps: int
    future_step_s: float
    requires_calibration: bool
    recon_offset_s: float | None = None
    history_fields: tuple[str, ...] = DEFAULT_HISTORY_FIELDS  # trajectory fields Valid_m requires finite
    future_fields: tuple[str, ...] = DEFAULT_FUTURE_FIELDS
    ego_fields: tuple[str, ...] = EGO_STATE_COLUMNS  # the anchor's own ego-state columns it reads

    def roles(self, rig: tuple[str, ...]) -> tuple[str, ...]:
        """The camera roles this contract needs on a dataset whose rig is ``rig``."""
        if self.cameras == "all":
            return tuple(r for r in CAMERA_ROLES if r in rig)
        return tuple(self.cameras)

    def history_offsets_s(self) -> list[float]:
        """(-(n-1)*step, ..., 0]: the current state is the last history step."""
        return [round(-(self.history_steps - 1 - i) * self.history_step_s, 9) for i in range(self.history_steps)]

    def future_offsets_s(self) -> list[float]:
        return [round((i + 1) * self.future_step_s, 9) for i in range(self.future_steps)]

    def as_record(self) -> dict[str, Any]:
        record = asdict(self)
        record["cameras"] = self.cameras if isinstance(self.cameras, str) else list(self.cameras)
        record["context_offsets_s"] = list(self.context_offsets_s)
        for key in ("history_fields", "future_fields", "ego_fields"):
            record[key] = list(getattr(self, key))
        return record


def _coerce(name: str, key: str, value: Any) -> Any:
    expected = _FIELDS.get(key)
    if expected is None:
        raise ContractError(f"contract {name!r}: unknown field {key!r} (known: {', '.join(sorted(_FIELDS))})")
    if expected is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ContractError(f"contract {name!r}: {key} must be a finite number, got {value!r}")
        return float(value)
    if expected is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ContractError(f"contract {name!r}: {key} must be an integer, got {value!r}")
    if not isinstance(value, expected):  # type: ignore[arg-type]
        raise ContractError(f"contract {name!r}: {key} has the wrong type ({type(value).__name__})")
    return value


def _build(name: str, spec: dict[str, Any]) -> Contract:
    values = {k: _coerce(name, k, v) for k, v in spec.items() if k != "extends"}
    missing = [k for k in _FIELDS if k not in values and k not in _OPTIONAL]
    if missing:
        raise ContractError(f"contract {name!r}: missing field(s) {missing}")
    cameras = values["cameras"]
    if isinstance(cameras, list):
        unknown = [c for c in cameras if c not in CAMERA_ROLES]
        if unknown or not cameras:
            raise ContractError(f"contract {name!r}: unknown camera roles {unknown} (known: {list(CAMERA_ROLES)})")
        cameras = tuple(cameras)
    elif cameras != "all":
        raise ContractError(f"contract {name!r}: cameras must be 'all' or a list of roles")
    offsets = values["context_offsets_s"]
    if not offsets or not all(isinstance(o, (int, float)) and math.isfinite(o) for o in offsets):
        raise ContractError(f"contract {name!r}: context_offsets_s must be a non-empty list of numbers")
    if len(offsets) > MAX_CONTEXT_OFFSETS:
        raise ContractError(f"contract {name!r}: {len(offsets)} context_offsets_s, at most {MAX_CONTEXT_OFFSETS}")
    for key in ("history_steps", "future_steps"):
        if not 1 <= values[key] <= MAX_STEPS:
            raise ContractError(f"contract {name!r}: {key} = {values[key]} must be between 1 and {MAX_STEPS}")
    if values["history_step_s"] <= 0 or values["future_step_s"] <= 0:
        raise ContractError(f"contract {name!r}: step sizes must be positive")
    far = [o for o in offsets if isinstance(o, bool) or abs(o) > MAX_SPAN_S]
    if far:
        raise ContractError(f"contract {name!r}: context_offsets_s {far} reach beyond {MAX_SPAN_S:g} s")
    for key, steps in (("history_step_s", "history_steps"), ("future_step_s", "future_steps")):
        if values[key] * values[steps] > MAX_SPAN_S:
            raise ContractError(f"contract {name!r}: {steps} x {key} = {values[key] * values[steps]:g} s, more than "
                                f"{MAX_SPAN_S:g} s")
    return Contract(
        name=name,
        description=values["description"],
        cameras=cameras,
        context_offsets_s=tuple(sorted(float(o) for o in offsets)),
        history_steps=values["history_steps"],
        history_step_s=values["history_step_s"],
        future_steps=values["future_steps"],
        future_step_s=values["future_step_s"],
        requires_calibration=values["requires_calibration"],
        recon_offset_s=values.get("recon_offset_s"),
        history_fields=_field_list(name, "history_fields", values.get("history_fields"), POINT_FIELDS,
                                   DEFAULT_HISTORY_FIELDS),
        future_fields=_field_list(name, "future_fields", values.get("future_fields"), POINT_FIELDS,
                                  DEFAULT_FUTURE_FIELDS),
        ego_fields=_field_list(name, "ego_fields", values.get("ego_fields"), EGO_STATE_COLUMNS, EGO_STATE_COLUMNS),
    )


def _field_list(name: str, key: str, value: list[Any] | None, allowed: tuple[str, ...],
                default: tuple[str, ...]) -> tuple[str, ...]:
    """A declared list of consumed fields, checked against ``allowed`` (absent: ``default``)."""
    if value is None:
        return default
    unknown = [v for v in value if v not in allowed]
    if unknown:
        raise ContractError(f"contract {name!r}: {key} has unknown field(s) {unknown} (known: {list(allowed)})")
    return tuple(dict.fromkeys(value))


def _default_specs() -> dict[str, dict[str, Any]]:
    text = resources.files("tsfreq.manifests").joinpath("contracts.toml").read_text()
    return tomllib.loads(text)


def load_contracts(override: Path | None = None) -> dict[str, Contract]:
    """The default contracts, with a user's TOML overrides and additions applied."""
    specs = _default_specs()
    if override is not None:
        if not override.is_file():
            raise ContractError(f"{override}: contracts file not found")
        try:
            user = tomllib.loads(override.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ContractError(f"{override}: not valid TOML ({exc})") from exc
        for name, spec in user.items():
            check_name(name, f"{override}: contract", ContractError)  # it names the model= folder
            if not isinstance(spec, dict):
                raise ContractError(f"{override}: [{name}] must be a table")
            base_name = spec.get("extends", name if name in specs else None)
            if base_name is None:
                specs[name] = dict(spec)
            elif base_name not in specs:
                raise ContractError(f"{override}: [{name}] extends unknown contract {base_name!r}")
            else:
                specs[name] = {**specs[base_name], **spec}
    return {name: _build(name, spec) for name, spec in specs.items()}


def resolve_contracts(names: list[str] | None, override: Path | None = None) -> list[Contract]:
    """Contracts by name (default: all, in file order); unknown names are a clear error."""
    contracts = load_contracts(override)
    if not names:
        return list(contracts.values())
    unknown = [n for n in names if n not in contracts]
    if unknown:
        raise ContractError(f"--model: unknown contract(s) {unknown}; known: {', '.join(contracts)}")
    return [contracts[n] for n in dict.fromkeys(names)]
