"""Fixed-point core of the firmware: every Q-format helper in one module (libfixmath style).

Conventions
-----------
* A value ``x`` in format Qm.f is the integer ``round(x_real * 2**f)``; ``f`` (the number of
  fractional bits) is passed explicitly as ``s`` to every helper that needs it.
* Widths are those of the C port: values are int16/int32, products and accumulators int64.
  Python ints never overflow, so the width is enforced where the C code would enforce it:
  the ``sat*``/``wrap*`` helpers and the saturating operations below.
* Saturating versions stand side by side with the plain (wrapping, as C would) ones, as in
  libfixmath (``fix16_add`` / ``fix16_sadd``): ``add32``/``sadd32``, ``mul_q``/``smul_q`` ...
  The ``*_ovf`` variants return ``(value, overflowed)`` so a step can flag saturation.
* Rounding is round-half-up (add half an LSB, then arithmetic shift right = floor).
* Nothing here uses a Python float, not even at import: the log2/exp2 tables are built by
  integer iteration (repeated squaring and integer square roots).

Error bounds (tested against float in tests/test_fixedpoint.py, documented in docs/firmware.md)
-------------------------------------------------------------------------------------------------
* ``mul_q``/``smul_q``: exact product rounded to the output LSB: |err| <= 0.5 LSB.
* ``div_q``/``sdiv_q``: |err| <= 0.5 LSB (rounded quotient), b == 0 saturates and flags.
* ``isqrt``: exact floor; ``sqrt_q``: floor of the exact root, |err| < 1 LSB.
* ``log2_q``: |err| <= 2**-18 absolute (table of 257 entries in Q28, linear interpolation: the
  interpolation error of log2(1+t) with h = 1/256 is h^2/8 * max|f''| = 2.8e-6), plus output rounding.
* ``exp2_q``: relative error <= 2**-19 (table of 257 entries in Q30, linear interpolation,
  h^2/8 * ln2^2 * 2 = 1.8e-6), plus 1 LSB of output rounding.
* ``exp_q``: relative error <= 2**-18 plus 1 LSB; ``log_q``: |err| <= 2**-18 * ln 2 + 1 LSB.
* ``spow``: sign(x)*|x|**(num/den): |err| <= |result| * 2**-18 * (1 + |num/den|) + 1 LSB
  (the log2 error scaled by the exponent, then the exp2 error).
"""
from __future__ import annotations

# --------------------------------------------------------------------------- widths
I16_MIN = -(1 << 15)
I16_MAX = (1 << 15) - 1
U16_MAX = (1 << 16) - 1
I32_MIN = -(1 << 31)
I32_MAX = (1 << 31) - 1
I64_MIN = -(1 << 63)
I64_MAX = (1 << 63) - 1

ONE_Q16 = 1 << 16


def sat16(x: int) -> int:
    """Clamp to int16."""
    return I16_MIN if x < I16_MIN else (I16_MAX if x > I16_MAX else x)


def satu16(x: int) -> int:
    """Clamp to uint16."""
    return 0 if x < 0 else (U16_MAX if x > U16_MAX else x)


def sat32(x: int) -> int:
    """Clamp to int32."""
    return I32_MIN if x < I32_MIN else (I32_MAX if x > I32_MAX else x)


def sat64(x: int) -> int:
    """Clamp to int64."""
    return I64_MIN if x < I64_MIN else (I64_MAX if x > I64_MAX else x)


def sat32_ovf(x: int) -> tuple[int, bool]:
    """Clamp to int32 and report whether it clamped."""
    if x > I32_MAX:
        return I32_MAX, True
    if x < I32_MIN:
        return I32_MIN, True
    return x, False


def clamp(x: int, lo: int, hi: int) -> int:
    """Clamp to [lo, hi] (a declared range narrower than the width)."""
    return lo if x < lo else (hi if x > hi else x)


def wrap16(x: int) -> int:
    """Two's complement wrap to int16 (what C does on overflow)."""
    return ((x + (1 << 15)) & 0xFFFF) - (1 << 15)


def wrap32(x: int) -> int:
    """Two's complement wrap to int32 (what C does on overflow)."""
    return ((x + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)


# --------------------------------------------------------------------------- add / sub
def add32(a: int, b: int) -> int:
    """int32 add, wrapping (fix16_add)."""
    return wrap32(a + b)


def sadd32(a: int, b: int) -> int:
    """int32 add, saturating (fix16_sadd)."""
    return sat32(a + b)


def sub32(a: int, b: int) -> int:
    """int32 subtract, wrapping (fix16_sub)."""
    return wrap32(a - b)


def ssub32(a: int, b: int) -> int:
    """int32 subtract, saturating (fix16_ssub)."""
    return sat32(a - b)


# --------------------------------------------------------------------------- multiply
def rshift_round(x: int, s: int) -> int:
    """Arithmetic shift right by s with round-half-up (s >= 0); left shift for s < 0."""
    if s <= 0:
        return x << -s
    return (x + (1 << (s - 1))) >> s


def mul_q(a: int, b: int, s: int) -> int:
    """(a*b) >> s, rounded, int64 product, result wrapped to int32 (fix16_mul)."""
    return wrap32((a * b + (1 << (s - 1))) >> s) if s > 0 else wrap32(a * b)


def smul_q(a: int, b: int, s: int) -> int:
    """(a*b) >> s, rounded, saturated to int32 (fix16_smul)."""
    return sat32((a * b + (1 << (s - 1))) >> s) if s > 0 else sat32(a * b)


def smul_q_ovf(a: int, b: int, s: int) -> tuple[int, bool]:
    """smul_q that also reports saturation."""
    return sat32_ovf((a * b + (1 << (s - 1))) >> s if s > 0 else a * b)


# --------------------------------------------------------------------------- divide
def div_q(a: int, b: int, s: int) -> int:
    """round((a << s) / b) in int64, wrapped to int32 (fix16_div). b == 0 gives I32_MIN (libfixmath's fix16_overflow)."""
    if b == 0:
        return I32_MIN
    if b < 0:
        a, b = -a, -b
    return wrap32(((a << s) + (b >> 1)) // b)


def sdiv_q(a: int, b: int, s: int) -> int:
    """round((a << s) / b) saturated to int32 (fix16_sdiv); b == 0 saturates by the sign of a."""
    if b == 0:
        return I32_MAX if a >= 0 else I32_MIN
    if b < 0:
        a, b = -a, -b
    return sat32(((a << s) + (b >> 1)) // b)


def sdiv_q_ovf(a: int, b: int, s: int) -> tuple[int, bool]:
    """sdiv_q that also reports saturation (and division by zero)."""
    if b == 0:
        return (I32_MAX if a >= 0 else I32_MIN), True
    if b < 0:
        a, b = -a, -b
    return sat32_ovf(((a << s) + (b >> 1)) // b)


# --------------------------------------------------------------------------- square root
def isqrt(n: int) -> int:
    """floor(sqrt(n)) for n >= 0 by integer Newton iteration (exact); n < 0 gives 0."""
    if n <= 0:
        return 0
    x = 1 << ((n.bit_length() + 1) >> 1)
    while True:
        y = (x + n // x) >> 1
        if y >= x:
            return x
        x = y


def sqrt_q(x: int, s: int) -> int:
    """sqrt of a Q(s) value, result in Q(s): floor(sqrt(x << s)); x < 0 gives 0 (fix16_sqrt)."""
    return isqrt(x << s) if x > 0 else 0


# --------------------------------------------------------------------------- tables (integer-built)
_TAB_BITS = 8                     # 256 intervals, 257 entries
_TAB_N = 1 << _TAB_BITS
_LOG2_FRAC = 28                   # LOG2_TAB in Q28: log2(1 + i/256)
_EXP2_FRAC = 30                   # EXP2_TAB in Q30: 2**(i/256)


def _log2_frac_bits(m: int, frac: int, nbits: int) -> int:
    """log2(m / 2**frac) for m/2**frac in [1, 2), to nbits fractional bits, by repeated squaring."""
    y = m
    out = 0
    for _ in range(nbits):
        y = (y * y) >> frac
        out <<= 1
        if y >= (2 << frac):
            y >>= 1
            out |= 1
    return out


def _build_log2_table() -> tuple[int, ...]:
    frac = 60
    tab = []
    for i in range(_TAB_N + 1):
        m = (1 << frac) + (i << (frac - _TAB_BITS))
        if i == _TAB_N:
            tab.append(1 << _LOG2_FRAC)
        else:
            v = _log2_frac_bits(m, frac, _LOG2_FRAC + 2)
            tab.append((v + 2) >> 2)
    return tuple(tab)


def _build_exp2_table() -> tuple[int, ...]:
    frac = 62
    # roots[k] = 2**(2**-(k+1)) in Q62, by repeated integer square roots of 2
    roots = []
    r = 2 << frac
    for _ in range(_TAB_BITS):
        r = isqrt(r << frac)
        roots.append(r)
    tab = []
    for i in range(_TAB_N + 1):
        if i == _TAB_N:
            tab.append(2 << _EXP2_FRAC)
            continue
        v = 1 << frac
        for k in range(_TAB_BITS):
            if i & (1 << (_TAB_BITS - 1 - k)):
                v = (v * roots[k]) >> frac
        tab.append((v + (1 << (frac - _EXP2_FRAC - 1))) >> (frac - _EXP2_FRAC))
    return tuple(tab)


LOG2_TAB = _build_log2_table()
EXP2_TAB = _build_exp2_table()
LOG2E_Q30 = 1549082005            # log2(e) in Q30
LN2_Q30 = 744261118               # ln(2) in Q30
LOG_OUT_FRAC = 24                 # log2_q / log_q output default Q7.24


# --------------------------------------------------------------------------- log / exp
def log2_q(x: int, s: int, s_out: int = LOG_OUT_FRAC) -> int:
    """log2(x * 2**-s) in Q(s_out), x > 0 (x <= 0 gives I32_MIN: -inf saturated)."""
    if x <= 0:
        return I32_MIN
    n = x.bit_length() - 1
    m = (x << (23 - n)) if n < 23 else (x >> (n - 23))        # m in [2**23, 2**24)
    idx = (m >> 15) & 0xFF
    t = m & 0x7FFF                                              # Q15 fraction of the interval
    lo = LOG2_TAB[idx]
    frac28 = lo + (((LOG2_TAB[idx + 1] - lo) * t + (1 << 14)) >> 15)
    return sat32(((n - s) << s_out) + rshift_round(frac28, _LOG2_FRAC - s_out))


def exp2_q(y: int, s_y: int, s_out: int) -> int:
    """2**(y * 2**-s_y) in Q(s_out), s_y >= 8, saturated to int32 (underflow gives 0)."""
    ip = y >> s_y
    tb = s_y - _TAB_BITS
    f = y - (ip << s_y)
    idx = f >> tb
    t = f - (idx << tb)
    lo = EXP2_TAB[idx]
    m = lo + (((EXP2_TAB[idx + 1] - lo) * t + ((1 << tb) >> 1)) >> tb)     # Q30 in [1, 2]
    sh = _EXP2_FRAC - s_out - ip
    if sh > 62:
        return 0
    if sh <= 0:
        return sat32(m << -sh)
    return sat32((m + (1 << (sh - 1))) >> sh)


def exp_q(x: int, s: int, s_out: int | None = None) -> int:
    """e**(x * 2**-s) in Q(s_out) (default s), saturated to int32."""
    sh = s + 6                                           # x*log2(e) in Q24
    y = (x * LOG2E_Q30 + (1 << (sh - 1))) >> sh
    return exp2_q(y, 24, s if s_out is None else s_out)


def log_q(x: int, s: int, s_out: int = LOG_OUT_FRAC) -> int:
    """ln(x * 2**-s) in Q(s_out), x > 0."""
    if x <= 0:
        return I32_MIN
    return sat32((log2_q(x, s, 24) * LN2_Q30 + (1 << (54 - s_out - 1))) >> (54 - s_out))


# --------------------------------------------------------------------------- signed fractional power
def spow(x: int, num: int, den: int, s: int, s_out: int) -> int:
    """sign(x) * |x * 2**-s|**(num/den) in Q(s_out), saturated to int32; spow(0) = 0.

    num/den may be negative (then the caller must bound |x| away from 0 first); den > 0.
    exp2_q(log2_q(|x|) * num / den), fused (the same operations, one call instead of three per use: it runs in
    the EMA law's every step).
    """
    if x == 0:
        return 0
    neg = x < 0
    ax = -x if neg else x
    # log2_q(ax, s, 24), inline
    n = ax.bit_length() - 1
    m = (ax << (23 - n)) if n < 23 else (ax >> (n - 23))
    idx = (m >> 15) & 0xFF
    lo = LOG2_TAB[idx]
    frac28 = lo + (((LOG2_TAB[idx + 1] - lo) * (m & 0x7FFF) + (1 << 14)) >> 15)
    l2 = ((n - s) << 24) + ((frac28 + 8) >> 4)                  # rshift_round(frac28, 28 - 24)
    l2 = I32_MIN if l2 < I32_MIN else (I32_MAX if l2 > I32_MAX else l2)
    l2 *= num
    y = (l2 + (den >> 1)) // den if l2 >= 0 else -((-l2 + (den >> 1)) // den)
    # exp2_q(y, 24, s_out), inline
    ip = y >> 24
    f = y - (ip << 24)
    idx = f >> 16
    t = f - (idx << 16)
    lo = EXP2_TAB[idx]
    r = lo + (((EXP2_TAB[idx + 1] - lo) * t + (1 << 15)) >> 16)     # Q30 in [1, 2]
    sh = _EXP2_FRAC - s_out - ip
    if sh > 62:
        r = 0
    elif sh <= 0:
        r <<= -sh
        r = I32_MAX if r > I32_MAX else r
    else:
        r = (r + (1 << (sh - 1))) >> sh
        r = I32_MAX if r > I32_MAX else r
    return -r if neg else r
