"""Elementary functions whose results do not depend on the CPU: sin, cos, arctan2, exp, log,
log1p and hypot of float64 arrays and scalars, built from IEEE-754 basic operations only.

numpy dispatches its transcendental ufuncs at run time, by CPU feature, to different
implementations (AVX-512 kernels for exp, log, log1p, arctan2 and `**`, others on AVX2 and
baseline CPUs; sin and cos go to the C library, which glibc again dispatches to FMA and
non-FMA builds), and those differ from each other by an ulp or so. Here every result comes
from `+ - * /`, `sqrt`, rounding to an integer, `frexp` / `ldexp`, `copysign` and comparisons,
each a separate operation that IEEE 754 rounds correctly (no fused multiply-add can form
across numpy calls or Python float operations), so the bits are the same under every SIMD
target, C library and BLAS. Python floats (and numpy float64 scalars) take a scalar path that
performs the same operations in the same order as the array path, so a value does not depend
on whether it was computed alone or in an array. The polynomials and range reductions are
fdlibm's (Sun Microsystems, as in FreeBSD's msun); errors are within an ulp or two (sin / cos of
|x| < ~1e6; larger arguments lose accuracy, not determinism).

The synthetic generator computes every value it writes with these, and without matrix
products (BLAS kernels differ by CPU too), so a seed gives the same shard bytes on any machine
with the same numpy / protobuf versions. Finite float64 inputs are the intended domain; NaN
propagates and infinities give the usual limits.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["arctan2", "cos", "exp", "hypot", "log", "log1p", "sin", "sincos", "unit"]


_SMALL = 8  # arrays up to this size go element by element through the scalar path (same bits)


def _scalar(x) -> bool:
    """A Python float / int or a numpy float64 scalar (a float subclass): the scalar path."""
    return isinstance(x, (float, int)) and not isinstance(x, bool)


# ---------------------------------------------------------------- sin, cos

_INV_PIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00  # the first 33 bits of pi/2: k * _PIO2_1 is exact for |k| < 2**20
_PIO2_1T = 6.07710050650619224932e-11  # pi/2 - _PIO2_1

_S1 = -1.66666666666666324348e-01
_S2 = 8.33333333332248946124e-03
_S3 = -1.98412698298579493134e-04
_S4 = 2.75573137070700676789e-06
_S5 = -2.50507602534068634195e-08
_S6 = 1.58969099521155010221e-10

_C1 = 4.16666666666666019037e-02
_C2 = -1.38888888888741095749e-03
_C3 = 2.48015872894767294178e-05
_C4 = -2.75573143513906633035e-07
_C5 = 2.08757232129817482790e-09
_C6 = -1.13596475577881948265e-11


def _kernels(r):
    """sin(r), cos(r) for |r| <= ~pi/4 (fdlibm __kernel_sin / __kernel_cos without the tail);
    operators only, so floats and arrays go through the same operations."""
    z = r * r
    w = z * z
    s = r + (z * r) * (_S1 + z * ((_S2 + z * (_S3 + z * _S4)) + z * w * (_S5 + z * _S6)))
    cr = z * (_C1 + z * (_C2 + z * _C3)) + w * w * (_C4 + z * (_C5 + z * _C6))
    hz = 0.5 * z
    one_hz = 1.0 - hz
    c = one_hz + (((1.0 - one_hz) - hz) + z * cr)
    return s, c


def _reduced(x, k):
    """x - k * pi/2 (k integral)."""
    return (x - k * _PIO2_1) - k * _PIO2_1T


def sincos(x):
    """(sin(x), cos(x)) from one range reduction; floats for a scalar, else arrays."""
    if _scalar(x):
        x = float(x)
        if not math.isfinite(x):
            return math.nan, math.nan
        k = float(round(x * _INV_PIO2))  # round half to even, as np.rint
        q = k - 4.0 * math.floor(k * 0.25)
        s, c = _kernels(_reduced(x, k))
        return ((s, c, -s, -c)[int(q)], (c, -s, -c, s)[int(q)])
    a = np.asarray(x, dtype=np.float64)
    if a.size <= _SMALL:
        pairs = [sincos(v) for v in a.ravel().tolist()]
        return (np.array([p[0] for p in pairs]).reshape(a.shape),
                np.array([p[1] for p in pairs]).reshape(a.shape))
    with np.errstate(invalid="ignore"):
        k = np.rint(a * _INV_PIO2)
        q = k - 4.0 * np.floor(k * 0.25)
        s, c = _kernels(_reduced(a, k))  # NaN for NaN / inf arguments, whatever q is
    odd = (q == 1.0) | (q == 3.0)
    sin_ = np.where(odd, c, s)
    cos_ = np.where(odd, s, c)
    return (np.where(q >= 2.0, -sin_, sin_),  # quadrants 2, 3: -s, -c
            np.where((q == 1.0) | (q == 2.0), -cos_, cos_))  # quadrants 1, 2: -s, -c


def sin(x):
    return sincos(x)[0]


def cos(x):
    return sincos(x)[1]


def unit(angle) -> np.ndarray:
    """(cos a, sin a) of a scalar angle, as an array (2,)."""
    s, c = sincos(float(angle))
    return np.array([c, s])


# ---------------------------------------------------------------- arctan2

# atan(t), t >= 0, reduced into one of five intervals (fdlibm s_atan.c): u = (a t - b) / (c + d t)
# and atan(t) = hi - ((u * S(u) - lo) - u); the first interval (hi = lo = 0) is u - u * S(u).
_ATAN_EDGES = np.array([0.4375, 0.6875, 1.1875, 2.4375])
_ATAN_COEF = np.array([  # a, b, c, d, hi, lo per interval
    (1.0, 0.0, 1.0, 0.0, 0.0, 0.0),
    (2.0, 1.0, 2.0, 1.0, 4.63647609000806093515e-01, 2.26987774529616870924e-17),
    (1.0, 1.0, 1.0, 1.0, 7.85398163397448278999e-01, 3.06161699786838301793e-17),
    (1.0, 1.5, 1.0, 1.5, 9.82793723247329054082e-01, 1.39033110312309984516e-17),
    (0.0, 1.0, 0.0, 1.0, 1.57079632679489655800e+00, 6.12323399573676603587e-17)])
_ATAN_ROWS = [tuple(float(v) for v in row) for row in _ATAN_COEF]
_AT = (3.33333333333329318027e-01, -1.99999999998764832476e-01, 1.42857142725034663711e-01,
       -1.11111104054623557880e-01, 9.09088713343650656196e-02, -7.69187620504482999495e-02,
       6.66107313738753120669e-02, -5.83357013379057348645e-02, 4.97687799461593236017e-02,
       -3.65315727442169155270e-02, 1.62858201153657823623e-02)
_T_MAX = 1e300  # atan(t) rounds to pi/2 long before; keeps 0 * t finite
_PI = 3.1415926535897931160e+00
_PI_LO = 1.2246467991473531772e-16


def _atan(t, a, b, c, d, hi, lo):
    u = (a * t - b) / (c + d * t)
    z = u * u
    w = z * z
    k = _AT
    s1 = z * (k[0] + w * (k[2] + w * (k[4] + w * (k[6] + w * (k[8] + w * k[10])))))
    s2 = w * (k[1] + w * (k[3] + w * (k[5] + w * (k[7] + w * k[9]))))
    return hi - ((u * (s1 + s2) - lo) - u)


def arctan2(y, x):
    """The angle of (x, y) in [-pi, pi], as numpy's arctan2 (signed zeros included)."""
    if _scalar(y) and _scalar(x):
        y, x = float(y), float(x)
        if y != y or x != x:
            return math.nan
        ay, ax = abs(y), abs(x)
        if ay == ax:  # 0/0 -> 0, inf/inf -> 1
            t = 0.0 if ay == 0.0 else 1.0
        elif ax == 0.0:
            t = math.inf
        else:
            t = ay / ax
        t = min(t, _T_MAX)
        row = _ATAN_ROWS[(t >= 0.4375) + (t >= 0.6875) + (t >= 1.1875) + (t >= 2.4375)]
        z = _atan(t, *row)
        if math.copysign(1.0, x) < 0.0:  # left half-plane (x = -0 too)
            z = _PI - (z - _PI_LO)
        return math.copysign(z, y)
    ya, xa = np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64)
    if ya.size <= _SMALL and xa.size <= _SMALL:
        yb, xb = np.broadcast_arrays(ya, xa)
        return np.array([arctan2(u, v) for u, v in zip(yb.ravel().tolist(), xb.ravel().tolist())]
                        ).reshape(yb.shape)
    ay, ax = np.abs(ya), np.abs(xa)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ay == ax, np.where(ay == 0.0, 0.0, 1.0), ay / ax)
    t = np.minimum(t, _T_MAX)  # NaN stays NaN
    coef = _ATAN_COEF[np.searchsorted(_ATAN_EDGES, t, side="right")]  # NaN -> the last row
    z = _atan(t, *np.moveaxis(coef, -1, 0))
    z = np.where(np.signbit(xa), _PI - (z - _PI_LO), z)
    return np.copysign(z, ya)


# ---------------------------------------------------------------- exp, log, log1p

_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e+00
_P1 = 1.66666666666666019037e-01
_P2 = -2.77777777770155933842e-03
_P3 = 6.61375632143793436117e-05
_P4 = -1.65339022054652515390e-06
_P5 = 4.13813679705723846039e-08
_EXP_MAX = 709.782712893384  # above: inf
_EXP_MIN = -745.2  # below: 0


def _exp_mantissa(a, k):
    """e**(a - k ln2), k integral (fdlibm e_exp.c)."""
    hi = a - k * _LN2_HI
    lo = k * _LN2_LO
    r = hi - lo
    t = r * r
    c = r - t * (_P1 + t * (_P2 + t * (_P3 + t * (_P4 + t * _P5))))
    return 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)


def exp(x):
    """e**x; inf above ~709.78, 0 below ~-745.2."""
    if _scalar(x):
        a = float(x)
        if math.isnan(a) or a > _EXP_MAX or a < _EXP_MIN:
            return a if math.isnan(a) else math.inf if a > 0 else 0.0
        k = float(round(a * _INV_LN2))
        return math.ldexp(_exp_mantissa(a, k), int(k))  # exact, or a subnormal's rounding
    a = np.asarray(x, dtype=np.float64)
    inside = (a <= _EXP_MAX) & (a >= _EXP_MIN)  # False for NaN
    b = np.where(inside, a, 0.0)
    k = np.rint(b * _INV_LN2)
    with np.errstate(under="ignore"):
        out = np.ldexp(_exp_mantissa(b, k), k.astype(np.int64))
    out = np.where(inside, out, np.where(a > 0, np.inf, 0.0))
    return np.where(np.isnan(a), a, out)


_LG = (6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01,
       2.222219843214978396e-01, 1.818357216161805012e-01, 1.531383769920937332e-01,
       1.479819860511658591e-01)
_SQRT1_2 = 0.70710678118654752440


def _log_reduced(m, k):
    """log(m * 2**k), m in [sqrt(1/2), sqrt(2)) (fdlibm e_log.c)."""
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    g = _LG
    t1 = w * (g[1] + w * (g[3] + w * g[5]))
    t2 = z * (g[0] + w * (g[2] + w * (g[4] + w * g[6])))
    hfsq = 0.5 * f * f
    return k * _LN2_HI - ((hfsq - (s * (hfsq + (t1 + t2)) + k * _LN2_LO)) - f)


def _log_scalar(a: float) -> float:
    if math.isnan(a) or a < 0.0:
        return math.nan
    if a == 0.0:
        return -math.inf
    if math.isinf(a):
        return math.inf
    m, e = math.frexp(a)  # a = m * 2**e, m in [0.5, 1): exact
    if m < _SQRT1_2:
        m, e = m * 2.0, e - 1
    return _log_reduced(m, float(e))


def _log_array(a: np.ndarray) -> np.ndarray:
    ok = (a > 0.0) & np.isfinite(a)
    m, e = np.frexp(np.where(ok, a, 1.0))
    low = m < _SQRT1_2
    out = _log_reduced(np.where(low, m * 2.0, m), (e - low).astype(np.float64))
    out = np.where(ok, out, np.where(a == 0.0, -np.inf, np.where(a > 0.0, np.inf, np.nan)))
    return np.where(np.isnan(a), a, out)


def log(x):
    """Natural logarithm; -inf at 0, NaN below."""
    if _scalar(x):
        return _log_scalar(float(x))
    return _log_array(np.asarray(x, dtype=np.float64))


def log1p(x):
    """log(1 + x), accurate for small x: log(u) * (x / (u - 1)) with u = 1 + x rounded."""
    if _scalar(x):
        a = float(x)
        u = 1.0 + a
        if u == 1.0 or math.isnan(a):
            return a
        if u <= 0.0 or math.isinf(a):
            return _log_scalar(u)
        return _log_scalar(u) * (a / (u - 1.0))
    a = np.asarray(x, dtype=np.float64)
    u = 1.0 + a
    plain = (u == 1.0) | np.isnan(a)
    direct = (u <= 0.0) | np.isinf(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        scaled = _log_array(u) * (a / (u - 1.0))
    return np.where(plain, a, np.where(direct, _log_array(u), scaled))


# ---------------------------------------------------------------- hypot


def hypot(x, y):
    """sqrt(x*x + y*y) (the C library's hypot differs between libraries); moderate inputs."""
    if _scalar(x) and _scalar(y):
        x, y = float(x), float(y)
        return math.sqrt(x * x + y * y)
    xa, ya = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    return np.sqrt(xa * xa + ya * ya)
