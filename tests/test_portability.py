"""Another machine, simulated: the golden builds must not depend on the last bits of libm.

IEEE 754 fixes the result of + - * / and sqrt, not of sin, cos, atan2, hypot, exp or log:
NumPy dispatches those to different (vectorised) code on different CPUs and a library
build may change them. The content hash covers exact float bits, so a manifest is only
reproducible if no such last bit can reach a stored value (docs/timeline.md, "Numeric
portability"). Two ways of being another machine are simulated here, each in a fresh
interpreter (and for any worker process it starts) with its own sample cache:

- every transcendental function of NumPy and ``math`` the pipeline could call returns
  its true result moved by one ulp in a random direction (``sitecustomize`` below);
- NumPy's CPU dispatch is disabled (``NPY_DISABLE_CPU_FEATURES``), so its ufuncs take
  their baseline code paths, as on a CPU without AVX2 / AVX-512.

Both must reproduce the committed golden cards exactly.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from fractions import Fraction
from math import factorial
from pathlib import Path
from typing import Any

import mpmath
import numpy as np
import pytest

from tsfreq import geometry
from tsfreq.manifests.golden import available_datasets, card_path, compare_card

ROOT = Path(__file__).resolve().parents[1]
CARDS = ROOT / "manifests"

# Functions whose last bit IEEE 754 leaves to the implementation (sqrt is correctly rounded).
NUMPY_TRANSCENDENTAL = (
    "sin", "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "hypot", "sinh", "cosh", "tanh",
    "arcsinh", "arccosh", "arctanh", "exp", "exp2", "expm1", "log", "log2", "log10", "log1p",
    "logaddexp", "logaddexp2", "power", "float_power", "cbrt",
)
MATH_TRANSCENDENTAL = (
    "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "hypot", "sinh", "cosh", "tanh", "asinh",
    "acosh", "atanh", "exp", "exp2", "expm1", "log", "log2", "log10", "log1p", "pow", "cbrt", "dist",
)

SITECUSTOMIZE = f'''
"""Installed by tests/test_portability.py: one-ulp perturbation of libm-like functions."""
import math
import os

import numpy as np

_rng = np.random.default_rng(int(os.environ["TSFREQ_TEST_ULP_SEED"]))


def _nudge(result):
    """Move every finite non-zero float of ``result`` one ulp up or down, at random."""
    array = np.asarray(result)
    if array.dtype.kind != "f":
        return result
    step = np.where(_rng.random(array.shape) < 0.5, -np.inf, np.inf)
    moved = np.where(np.isfinite(array) & (array != 0), np.nextafter(array, step), array).astype(array.dtype)
    return moved if isinstance(result, np.ndarray) else moved[()]


def _numpy(name):
    true = getattr(np, name)

    def perturbed(*args, **kwargs):
        out = kwargs.get("out")
        result = _nudge(true(*args, **kwargs))
        if out is not None:
            target = out[0] if isinstance(out, tuple) else out
            target[...] = result
            return target
        return result

    perturbed.__name__ = name
    return perturbed


def _math(name):
    true = getattr(math, name)

    def perturbed(*args):
        result = true(*args)
        if not isinstance(result, float) or not math.isfinite(result) or result == 0:
            return result
        return math.nextafter(result, math.inf if _rng.random() < 0.5 else -math.inf)

    perturbed.__name__ = name
    return perturbed


for _name in {NUMPY_TRANSCENDENTAL!r}:
    if hasattr(np, _name):
        setattr(np, _name, _numpy(_name))
for _name in {MATH_TRANSCENDENTAL!r}:
    if hasattr(math, _name):
        setattr(math, _name, _math(_name))
'''

BUILD_CARDS = """
import json, sys
from tsfreq.manifests.golden import build_card
print(json.dumps({d: build_card(d) for d in sys.argv[1:]}))
"""

GENERATE = """
import sys
from tsfreq.sample_data import bundled_root
for d in sys.argv[1:]:
    bundled_root(d)
"""

# NumPy 2.x dispatch targets on x86-64 (older NumPy names them per feature); names the running
# build does not know are left out, and the test checks that the variable took effect.
DISPATCH_TARGETS = ("X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR", "AVX512F", "AVX512_SKX", "AVX2", "FMA3",
                    "ASIMDHP", "ASIMDDP", "ASIMDFHM", "SVE")


def _run(code: str, args: list[str], env: dict[str, str]) -> str:
    done = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr[-4000:]
    return done.stdout


def _environment(home: Path, **extra: str) -> dict[str, str]:
    """A child environment with its own HOME and sample cache: never the user's cache."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TSFREQ_", "NPY_"))}
    env.update(HOME=str(home), TSFREQ_CACHE_DIR=str(home / "cache"), PYTHONHASHSEED="0", **extra)
    return env


def _mismatches(cards: dict[str, dict]) -> list[str]:
    lines = []
    for dataset, card in cards.items():
        committed = json.loads(card_path(CARDS, dataset).read_text())
        assert {p: v["rows"] for p, v in card["partitions"].items()} == {
            p: v["rows"] for p, v in committed["partitions"].items()
        }, f"{dataset}: row counts differ"
        diffs = compare_card(committed, card)
        if diffs:
            lines.append(f"{dataset}: {len(diffs)} of {len(committed['partitions'])} partitions differ")
            lines.extend(diffs[:3])
    return lines


@pytest.fixture(scope="module")
def fresh_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A home whose cache holds the samples, generated there once by an unperturbed interpreter."""
    home = tmp_path_factory.mktemp("portable-home")
    _run(GENERATE, available_datasets(), _environment(home))
    return home


def test_one_ulp_in_every_transcendental_function_changes_no_content_hash(fresh_home: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    probe = "import numpy as np, math; print(np.sin(np.array([0.5]))[0] != 0.479425538604203, math.atan2(1, 2))"
    failures = []
    for seed in ("1", "2"):
        env = _environment(fresh_home, TSFREQ_TEST_ULP_SEED=seed,
                           PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        assert _run(probe, [], env).split()[0] == "True", "the perturbation was not installed"
        cards = json.loads(_run(BUILD_CARDS, available_datasets(), env))
        failures += [f"seed {seed}: {line}" for line in _mismatches(cards)]
    assert not failures, "\n".join(failures)


SAMPLE_DIGESTS = """
import hashlib, sys
from pathlib import Path
from tsfreq.sample_data import write_sample
out = Path(sys.argv[1])
for d in sys.argv[2:]:
    write_sample(d, out / d)
    h = hashlib.sha256()
    for f in sorted(p for p in (out / d).rglob("*") if p.is_file()):
        h.update(str(f.relative_to(out)).encode() + f.read_bytes())
    print(d, h.hexdigest())
"""


def test_one_ulp_changes_no_byte_of_the_generated_samples(tmp_path: Path) -> None:
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    plain = _run(SAMPLE_DIGESTS, [str(tmp_path / "plain"), *available_datasets()], _environment(tmp_path))
    nudged = _run(SAMPLE_DIGESTS, [str(tmp_path / "nudged"), *available_datasets()],
                  _environment(tmp_path, TSFREQ_TEST_ULP_SEED="1", PYTHONPATH=str(site)))
    assert plain == nudged


def test_numpy_without_cpu_dispatch_builds_the_same_cards(fresh_home: Path) -> None:
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__ as known
    except ImportError:  # NumPy 1.x
        from numpy.core._multiarray_umath import __cpu_dispatch__ as known
    disabled = [t for t in DISPATCH_TARGETS if t in known]
    if not disabled:
        pytest.skip(f"no known CPU dispatch target in this NumPy build ({np.__version__})")
    env = _environment(fresh_home, NPY_DISABLE_CPU_FEATURES=" ".join(disabled))
    cards = json.loads(_run(BUILD_CARDS, available_datasets(), env))
    mismatches = _mismatches(cards)
    assert not mismatches, "\n".join(mismatches)


PIPELINE = [
    ROOT / "tsfreq" / p
    for p in (
        "adapters/pave.py", "adapters/waymo.py", "adapters/nuscenes.py", "adapters/timeline.py", "adapters/base.py",
        "manifests/validity.py", "manifests/sampling.py", "manifests/builder.py", "manifests/assemble.py",
        "timeline.py",
    )
]
# transcendental calls that bypass the perturbation above: NumPy/math aliases, pyarrow.compute,
# Polars expressions and SQL (DuckDB) functions
FORBIDDEN = re.compile(
    r"\b(np|numpy|math)\.(" + "|".join(sorted(set(NUMPY_TRANSCENDENTAL + MATH_TRANSCENDENTAL))) + r")\b"
    r"|\bpc\.(sin|cos|tan|asin|acos|atan|atan2|ln|log\w*|power)\b"
    r"|\bpl\.arctan2"
    r"|\.(sin|cos|tan|arcsin|arccos|arctan|exp|log|log1p|pow)\(\)"
    r"|(?<![\w.])(atan2|atan|asin|acos|sin|cos|tan|ln|log|exp|power|pow|degrees|radians)\s*\("
)


@pytest.mark.parametrize("path", PIPELINE, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_pipeline_calls_no_library_transcendental_function(path: Path) -> None:
    hits = [
        f"{path.name}:{n}: {line.strip()}"
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if FORBIDDEN.search(line.split("#", 1)[0])
    ]
    assert not hits, "use tsfreq.geometry instead:\n" + "\n".join(hits)


# --------------------------------------------------------------------------- tsfreq.geometry itself


def _ulps(value: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Distance from the correctly rounded ``true`` value, in units of its last place."""
    spacing = np.spacing(np.abs(true))
    return np.abs(value - true) / np.where(spacing == 0, 5e-324, spacing)


def _exact(f: Callable[..., Any], *columns: np.ndarray) -> np.ndarray:
    """``f`` at 120 bits in mpmath, rounded once to the nearest double."""
    with mpmath.workprec(120):
        return np.array([float(f(*(mpmath.mpf(float(v)) for v in row))) for row in zip(*columns, strict=True)])


RNG = np.random.default_rng(20261222)
ANGLES = np.concatenate([
    RNG.uniform(-7, 7, 1500), RNG.uniform(-800, 800, 800), RNG.uniform(-1e-3, 1e-3, 200),
    10.0 ** RNG.uniform(-300, -1, 200), RNG.uniform(-8e5, 8e5, 300),
    np.arange(-64, 65) * (np.pi / 4), np.nextafter(np.arange(-8, 9) * (np.pi / 2), np.inf),
])
PLANE = RNG.normal(size=(2, 3000)) * 10.0 ** RNG.uniform(-6, 6, (2, 3000))


def test_sin_and_cos_are_within_two_ulp_of_the_true_values() -> None:
    sin, cos = geometry.sincos(ANGLES)
    for value, true in ((sin, _exact(mpmath.sin, ANGLES)), (cos, _exact(mpmath.cos, ANGLES))):
        assert _ulps(value, true).max() <= 2.0 and (_ulps(value, true) == 0).mean() > 0.75


def test_atan2_and_hypot_are_within_two_ulp_of_the_true_values() -> None:
    y, x = PLANE
    y = np.concatenate([y, np.zeros(5), RNG.normal(size=5), np.tan(np.arange(1, 16) * np.pi / 32)])
    x = np.concatenate([x, RNG.normal(size=5), np.zeros(5), np.ones(15)])
    angle = _ulps(geometry.atan2(y, x), _exact(mpmath.atan2, y, x))
    assert angle.max() <= 2.0 and (angle == 0).mean() > 0.75
    assert _ulps(geometry.hypot(x, y), _exact(lambda a, b: mpmath.sqrt(a * a + b * b), x, y)).max() <= 1.0
    big = np.array([1e300, 3e-310, 1e200])
    assert _ulps(geometry.hypot(big, big / 3), _exact(lambda a, b: mpmath.sqrt(a * a + b * b), big, big / 3)).max() <= 1.0


SPECIAL = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, -1.0, 5e-324, -5e-324, 1e308, -1e308])


def _same(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((a == b) & (np.signbit(a) == np.signbit(b))) | (np.isnan(a) & np.isnan(b))


def test_special_values_are_those_of_numpy() -> None:
    y, x = (v.ravel() for v in np.meshgrid(SPECIAL, SPECIAL))
    with np.errstate(all="ignore"):
        want_atan2, want_hypot = np.arctan2(y, x), np.hypot(x, y)
        want_sin, want_cos = np.sin(SPECIAL[:9]), np.cos(SPECIAL[:9])
    close = _ulps(geometry.atan2(y, x), want_atan2) <= 1.0
    assert (_same(geometry.atan2(y, x), want_atan2) | (close & np.isfinite(want_atan2) & (want_atan2 != 0))).all()
    assert _same(geometry.hypot(x, y), want_hypot).all()
    sin, cos = geometry.sincos(SPECIAL[:9])  # 0, -0, inf, -inf, nan, 1, -1, tiny: exactly NumPy's
    assert _same(sin, want_sin).all() and _same(cos, want_cos).all()
    huge_sin, huge_cos = geometry.sincos(SPECIAL[9:])
    assert (np.abs(huge_sin) <= 1).all() and (np.abs(huge_cos) <= 1).all()  # reduced, not accurate
    assert geometry.atan2(np.float64(-0.0), -1.0) == -np.pi and geometry.atan2(0.0, -0.0) == np.pi


def test_symmetries_hold_exactly() -> None:
    sin, cos = geometry.sincos(ANGLES)
    minus_sin, minus_cos = geometry.sincos(-ANGLES)
    assert (minus_sin == -sin).all() and (minus_cos == cos).all()
    y, x = PLANE
    assert (geometry.atan2(-y, x) == -geometry.atan2(y, x)).all()
    assert (geometry.hypot(x, y) == geometry.hypot(-y, x)).all()


def test_wrap_angle_lands_in_minus_pi_pi_and_moves_by_whole_turns() -> None:
    wrapped = geometry.wrap_angle(ANGLES)
    assert (np.abs(wrapped) <= np.pi).all()
    small = np.abs(ANGLES) < 1000
    turns = (ANGLES[small] - wrapped[small]) / (2 * np.pi)
    assert np.abs(turns - np.round(turns)).max() < 1e-12
    assert (geometry.wrap_angle(ANGLES[np.abs(ANGLES) < 3.0]) == ANGLES[np.abs(ANGLES) < 3.0]).all()


def test_the_frame_rotation_is_the_inverse_of_the_rotation() -> None:
    u, v = PLANE
    yaw = RNG.uniform(-np.pi, np.pi, u.size)
    s, c = geometry.sincos(yaw)
    back = geometry.rotate(*geometry.to_frame(u, v, yaw), c, s)
    size = geometry.hypot(u, v)
    assert (np.abs(back[0] - u) <= 1e-15 * size).all() and (np.abs(back[1] - v) <= 1e-15 * size).all()


def test_every_coefficient_is_derived_here() -> None:
    assert tuple(float(Fraction((-1) ** n, factorial(2 * n + 1))) for n in range(1, 10)) == geometry.SIN_TAYLOR
    assert tuple(float(Fraction((-1) ** n, factorial(2 * n))) for n in range(2, 10)) == geometry.COS_TAYLOR
    assert tuple(float(Fraction((-1) ** n, 2 * n + 1)) for n in range(1, 9)) == geometry.ATAN_TAYLOR
    with mpmath.workprec(300):
        pio2 = mpmath.pi / 2
        parts = (geometry.PIO2_1, geometry.PIO2_2, geometry.PIO2_3)
        assert all(float(mpmath.mpf(p)) == p for p in parts)
        assert abs(pio2 - sum(mpmath.mpf(p) for p in parts)) < mpmath.mpf(2) ** -120
        for p in parts[:2]:  # 33 significant bits: k * p exact for |k| < 2**20
            assert int(mpmath.mpf(p) * 2 ** (32 - mpmath.floor(mpmath.log(p, 2)))) == mpmath.mpf(p) * 2 ** (
                32 - mpmath.floor(mpmath.log(p, 2)))
        for hi, lo, value in ((geometry.PI_HI, geometry.PI_LO, mpmath.pi), (geometry.PIO2_HI, geometry.PIO2_LO, pio2)):
            assert hi == float(value) and lo == float(value - hi)
        assert float(2 / mpmath.pi) == geometry.TWO_OVER_PI and float(1 / (2 * mpmath.pi)) == geometry.INV_TWO_PI
        for j, point in enumerate(geometry.ATAN_POINTS):
            assert point == float(mpmath.tan(j * mpmath.pi / 16))
            base = mpmath.atan(mpmath.mpf(point))
            assert geometry.ATAN_BASE_HI[j] == float(base)
            assert geometry.ATAN_BASE_LO[j] == float(base - geometry.ATAN_BASE_HI[j])
        assert tuple(float(mpmath.tan((j + 0.5) * mpmath.pi / 16)) for j in range(4)) == geometry.ATAN_SWITCH


def test_results_do_not_depend_on_the_block_size(monkeypatch: pytest.MonkeyPatch) -> None:
    y, x = PLANE
    whole = (geometry.sincos(ANGLES), geometry.atan2(y, x), geometry.hypot(x, y), geometry.wrap_angle(ANGLES))
    monkeypatch.setattr(geometry, "_BLOCK", 7)
    blocked = (geometry.sincos(ANGLES), geometry.atan2(y, x), geometry.hypot(x, y), geometry.wrap_angle(ANGLES))
    for a, b in zip(whole, blocked, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert geometry.atan2(1.0, 1.0).shape == () and geometry.sincos(np.zeros((2, 3)))[0].shape == (2, 3)


def test_build_json_records_the_numeric_environment(tmp_path: Path) -> None:
    from tsfreq.manifests.builder import BuildOptions, build_manifests

    report = build_manifests(BuildOptions("pave", [2.0], tmp_path / "m", models=["autovla"]))
    record = json.loads((tmp_path / "m/timeline/dataset=pave/build.json").read_text())["environment"]
    assert record["libraries"]["numpy"] == np.__version__ and isinstance(record["cpu_features"], list)
    assert "environment" not in json.dumps(
        json.loads((tmp_path / "m" / report.partitions[0].path / "_manifest.json").read_text())["options"]
    )
