"""Angles and SE(2) in the plane, computed the same way on every machine.

IEEE 754 fixes the result of + - * / and sqrt (correctly rounded), not of sin, cos, atan2,
hypot or exp: NumPy dispatches those to different vectorised code on different CPUs (and
libm and library versions differ in their last bits). A manifest's content hash covers
exact float bits, so every value that reaches a manifest, timeline or pose table is
computed here from correctly rounded operations only (+ - * / sqrt, rint, floor,
comparisons, copysign), each a separate NumPy ufunc call in a fixed order, so no
compiler can fuse or reorder them. The result is the same bits on every CPU, NumPy build
and thread count (docs/timeline.md, "Numeric portability").

Accuracy: within 2 ulp of the correctly rounded value, and equal to it for over 80 % of
arguments (tests/test_portability.py compares with mpmath at many points and with NumPy). Special values follow C99 Annex F as NumPy
does (signed zeros, infinities, NaN). sin/cos reduce the argument with a three-part
pi/2 (Cody-Waite), accurate for |x| up to 2**19 * pi/2 (about 8e5 rad); beyond that the
argument is first reduced by an exact fmod with the double nearest 2 pi, the same
everywhere but less accurate (angles here are wrapped headings and yaw sums, a few hundred
radians at most). Work is done in cache-sized blocks.

Coefficients: Taylor terms 1/k! and 1/k as the nearest doubles of exact rationals, the
splits of pi/2 and the atan breakpoints from mpmath at 300 bits; the tests recompute
every literal below.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

FloatArray = np.ndarray

# pi/2 = PIO2_1 + PIO2_2 + PIO2_3 (+ 1e-37): the first two have 33 significant bits, so k * PIO2_i
# is exact for |k| < 2**20.
PIO2_1 = 1.5707963267341256  # 0x1.921fb54400000p+0
PIO2_2 = 6.077100506303966e-11  # 0x1.0b4611a600000p-34
PIO2_3 = 2.0222662487959506e-21  # 0x1.3198a2e037073p-69
TWO_OVER_PI = 0.6366197723675814
INV_TWO_PI = 0.15915494309189535
PI_HI, PI_LO = 3.141592653589793, 1.2246467991473532e-16  # pi = HI + LO to 106 bits
PIO2_HI, PIO2_LO = 1.5707963267948966, 6.123233995736766e-17

# (-1)^n / (2n+1)!, n = 1..9 (sin) and (-1)^n / (2n)!, n = 2..9 (cos), nearest doubles
SIN_TAYLOR = (
    -0.16666666666666666, 0.008333333333333333, -0.0001984126984126984, 2.7557319223985893e-06,
    -2.505210838544172e-08, 1.6059043836821613e-10, -7.647163731819816e-13, 2.8114572543455206e-15,
    -8.22063524662433e-18,
)
COS_TAYLOR = (
    0.041666666666666664, -0.001388888888888889, 2.48015873015873e-05, -2.755731922398589e-07,
    2.08767569878681e-09, -1.1470745597729725e-11, 4.779477332387385e-14, -1.5619206968586225e-16,
)
# (-1)^n / (2n+1), n = 1..8 (atan)
ATAN_TAYLOR = (
    -0.3333333333333333, 0.2, -0.14285714285714285, 0.1111111111111111, -0.09090909090909091,
    0.07692307692307693, -0.06666666666666667, 0.058823529411764705,
)
# atan reduction for t in [0, 1]: c_j = tan(j pi/16) (nearest doubles), atan(c_j) = HI + LO, and the
# switch points tan((j + 1/2) pi/16), so that |atan((t - c_j) / (1 + t c_j))| <= pi/32.
ATAN_POINTS = (0.0, 0.198912367379658, 0.41421356237309503, 0.6681786379192989, 1.0)
ATAN_BASE_HI = (0.0, 0.19634954084936207, 0.39269908169872414, 0.5890486225480862, 0.7853981633974483)
ATAN_BASE_LO = (0.0, 6.846802412842648e-18, 3.060132146563891e-18, -5.412106055318847e-18, 3.061616997868383e-17)
ATAN_SWITCH = (0.09849140335716425, 0.3033466836073424, 0.5345111359507917, 0.8206787908286604)

_SCALE_UP, _SCALE_DOWN = 2.0**600, 2.0**-600
SINCOS_EXACT_LIMIT = 823_549.0  # 2**19 * pi/2: below it the Cody-Waite reduction is accurate
_TWO_PI = 6.283185307179586  # the double nearest 2 pi (for the reduction of larger arguments)
_BLOCK = 1 << 15  # elements per pass: the temporaries of one block stay in the CPU cache
_POINTS, _BASE_HI, _BASE_LO = (np.asarray(v) for v in (ATAN_POINTS, ATAN_BASE_HI, ATAN_BASE_LO))


def _blocks(kernel: Callable[..., tuple[FloatArray, ...]], n_out: int, *args: FloatArray | float) -> tuple[FloatArray, ...]:
    """Apply an elementwise ``kernel`` block by block over the broadcast float64 arguments."""
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in args))
    shape = arrays[0].shape
    flat = [np.ravel(a) for a in arrays]
    outs = tuple(np.empty(flat[0].size) for _ in range(n_out))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for start in range(0, flat[0].size, _BLOCK):
            part = slice(start, start + _BLOCK)
            for out, values in zip(outs, kernel(*(f[part] for f in flat)), strict=True):
                out[part] = values
    return tuple(o.reshape(shape) for o in outs)


def _horner(z: FloatArray, coefficients: tuple[float, ...]) -> FloatArray:
    """c0 + z (c1 + z (c2 + ...)), innermost first."""
    acc = z * coefficients[-1]
    acc += coefficients[-2]
    for c in reversed(coefficients[:-2]):
        acc *= z
        acc += c
    return acc


def _sincos(x: FloatArray) -> tuple[FloatArray, FloatArray]:
    large = np.abs(x) > SINCOS_EXACT_LIMIT
    if large.any():  # fmod is exact (C99 F.10.7.1): the same everywhere, if less accurate than below
        x = np.where(large, np.fmod(x, _TWO_PI), x)
    k = np.rint(x * TWO_OVER_PI)  # ties to even: sin stays exactly odd, cos exactly even
    r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_3  # |r| <= pi/4 (+ a rounding)
    z = r * r
    s = r + (r * z) * _horner(z, SIN_TAYLOR)
    half = 0.5 * z
    w = 1.0 - half
    c = w + (((1.0 - w) - half) + (z * z) * _horner(z, COS_TAYLOR))
    quadrant = k - 4.0 * np.floor(k * 0.25)  # 0, 1, 2, 3 (NaN for non-finite x)
    swap = (quadrant == 1.0) | (quadrant == 3.0)
    sin, cos = np.where(swap, c, s), np.where(swap, s, c)
    np.negative(sin, out=sin, where=quadrant >= 2.0)
    np.negative(cos, out=cos, where=(quadrant == 1.0) | (quadrant == 2.0))
    np.copyto(sin, x, where=x == 0.0)  # sin(-0) = -0
    return sin, cos


def sincos(x: FloatArray | float) -> tuple[FloatArray, FloatArray]:
    """(sin x, cos x), elementwise, as float64 arrays (NaN for non-finite x)."""
    sin, cos = _blocks(_sincos, 2, x)
    return sin, cos


def sin(x: FloatArray | float) -> FloatArray:
    return sincos(x)[0]


def cos(x: FloatArray | float) -> FloatArray:
    return sincos(x)[1]


def _atan2(y: FloatArray, x: FloatArray) -> tuple[FloatArray]:
    ax, ay = np.abs(x), np.abs(y)
    big, small = np.maximum(ax, ay), np.minimum(ax, ay)
    t = small / big  # in [0, 1]
    t[big == 0.0] = 0.0
    t[np.isinf(ax) & np.isinf(ay)] = 1.0
    j = (t > ATAN_SWITCH[0]).astype(np.intp)
    for switch in ATAN_SWITCH[1:]:
        j += t > switch
    point = _POINTS[j]
    u = (t - point) / (1.0 + t * point)  # at j = 0: (t - 0) / (1 + 0) = t exactly
    z = u * u
    r = _BASE_HI[j] + (_BASE_LO[j] + (u + (u * z) * _horner(z, ATAN_TAYLOR)))
    r = np.where(ay > ax, PIO2_HI - (r - PIO2_LO), r)  # the angle from the y axis: pi/2 - r
    r = np.where(np.signbit(x), PI_HI - (r - PI_LO), r)  # the left half plane (and x = -0): pi - r
    r = np.copysign(r, y)
    r[np.isnan(x) | np.isnan(y)] = np.nan
    return (r,)


def atan2(y: FloatArray | float, x: FloatArray | float) -> FloatArray:
    """The angle of (x, y) in [-pi, pi], elementwise; special values as C99's atan2."""
    return _blocks(_atan2, 1, y, x)[0]


def _hypot(x: FloatArray, y: FloatArray) -> tuple[FloatArray]:
    ax, ay = np.abs(x), np.abs(y)
    big = np.maximum(ax, ay)
    scale = np.where(big > 2.0**500, _SCALE_DOWN, np.where(big < 2.0**-500, _SCALE_UP, 1.0))  # powers of 2: exact
    ax *= scale
    ay *= scale
    h = np.sqrt(ax * ax + ay * ay) / scale
    h[np.isinf(x) | np.isinf(y)] = np.inf
    return (h,)


def hypot(x: FloatArray | float, y: FloatArray | float) -> FloatArray:
    """sqrt(x*x + y*y) without overflow or underflow in the squares; inf if either is infinite."""
    return _blocks(_hypot, 1, x, y)[0]


def _wrap(angle: FloatArray) -> tuple[FloatArray]:
    k4 = 4.0 * np.rint(angle * INV_TWO_PI)  # 4 k: exact, and 2 pi = 4 (PIO2_1 + PIO2_2 + PIO2_3)
    wrapped = ((angle - k4 * PIO2_1) - k4 * PIO2_2) - k4 * PIO2_3
    return (np.minimum(np.maximum(wrapped, -PI_HI), PI_HI),)  # a tie at +-pi may round one ulp outside


def wrap_angle(angle: FloatArray | float) -> FloatArray:
    """``angle`` minus the nearest multiple of 2 pi: in [-pi, pi] (either end only at an exact tie)."""
    return _blocks(_wrap, 1, angle)[0]


def heading(dx: FloatArray | float, dy: FloatArray | float) -> FloatArray:
    """Direction of the displacement (dx, dy), radians from the x axis, in [-pi, pi]."""
    return atan2(dy, dx)


def rotate(u: FloatArray, v: FloatArray, cos_a: FloatArray, sin_a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(u, v) rotated by the angle whose cosine and sine are given (counter-clockwise)."""
    return cos_a * u - sin_a * v, sin_a * u + cos_a * v


def to_frame(u: FloatArray, v: FloatArray, yaw: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A world-frame vector (u, v) expressed in a frame whose x axis points at ``yaw``."""
    s, c = sincos(yaw)
    return c * u + s * v, c * v - s * u



def numeric_environment() -> dict[str, object]:
    """The numeric libraries and CPU features of this process, for ``build.json`` (informational only).

    Nothing here is hashed: with the rule above, manifests do not depend on it. It is
    recorded so that a future mismatch between two machines can be explained.
    """
    import os
    import platform
    from importlib.metadata import PackageNotFoundError, version

    versions: dict[str, str | None] = {}
    for package in ("numpy", "polars", "pyarrow", "duckdb", "blake3"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    import importlib

    try:
        umath = importlib.import_module("numpy._core._multiarray_umath")
    except ImportError:  # NumPy 1.x
        umath = importlib.import_module("numpy.core._multiarray_umath")
    features = getattr(umath, "__cpu_features__", {})
    try:
        blas = importlib.import_module("numpy.__config__").CONFIG["Build Dependencies"]["blas"]
        blas_name = f"{blas.get('name')} {blas.get('version')}"
    except (AttributeError, KeyError, TypeError):
        blas_name = None
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "system": platform.system(),
        "libraries": versions,
        "numpy_blas": blas_name,
        "cpu_features": sorted(name for name, on in features.items() if on),
        "numpy_cpu_baseline": list(getattr(umath, "__cpu_baseline__", [])),
        "numpy_cpu_dispatch": list(getattr(umath, "__cpu_dispatch__", [])),
        "npy_disable_cpu_features": os.environ.get("NPY_DISABLE_CPU_FEATURES"),
    }
