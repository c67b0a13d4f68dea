"""Vectorised scan of plain numeric text: every token of a block as an exact decimal, rounded like ``float()``.

A block of lines holding only numbers (digits, sign, dot, exponent; blanks or
commas between them, the same count on every line) is tokenised with a few
numpy passes over its bytes; the digits of all tokens are then parsed at once
as integers (dot removed, signs and exponent markers turned into blanks), so a
token is ``(-1)**neg * mag * 10**(exp - frac)`` exactly. :func:`decimals_to_float`
rounds those to the nearest double, bit for bit what ``float()`` gives; the few
it cannot prove are left to ``float()``. Anything else in a block (a comment,
a letter, a malformed number, differing column counts) makes :func:`scan_block`
return None, so the strict per-row reader of :mod:`vio.datasets.table` decides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Scan", "decimals_to_float", "scan_block"]

#: Commas, exponent markers and signs become blanks and dots vanish: "-1.5e-3" -> " 15  3", two integers.
_TO_INTEGERS = bytes.maketrans(b",eE+-", b"     ")
_UINT64_MAX = np.iinfo(np.uint64).max
_UINT64_SAFE = np.uint64(2**64 - 2**11)  # the largest uint64 whose nearest double converts back
_POW10_HI = np.array([float(10**k) for k in range(45)])  # 10**k == hi + lo exactly for k <= 44
_POW10_LO = np.array([float(10**k - int(float(10**k))) for k in range(45)])
_SPLIT = 134217729.0  # 2**27 + 1, Veltkamp's splitter for exact products


@dataclass(frozen=True)
class Scan:
    """Every token of a block whose rows all have K columns, as a decimal: (N, K) arrays.

    ``(-1)**neg * mag * 10**(exp - frac)`` is the token's value: ``mag`` the
    uint64 integer of its digits (dot removed), ``frac`` the digits after the
    dot, ``exp`` the written exponent, ``neg`` the sign (so ``-0.0`` stays
    negative); ``plain``: no dot and no exponent; ``wide``: the digits overflow
    uint64 (``mag`` meaningless); ``data[start:end]`` is the token's text.
    """

    mag: np.ndarray
    frac: np.ndarray
    exp: np.ndarray
    neg: np.ndarray
    plain: np.ndarray
    wide: np.ndarray
    start: np.ndarray
    end: np.ndarray
    data: bytes

    def token(self, i: int, c: int) -> str:
        """The text of row ``i``'s token ``c``."""
        return self.data[int(self.start[i, c]):int(self.end[i, c])].decode("ascii")


def scan_block(data: bytes, counts: tuple[int, ...]) -> tuple[Scan, np.ndarray] | None:
    """Tokenise an all-numeric block of lines at once: (scan, (N,) 0-based line index of each row).

    None when the block holds anything the per-row reader must judge (other
    bytes, comments, a lone CR, rows of differing or unexpected column counts,
    a malformed number): that reader then gives the exact error or result.
    """
    if not data.endswith(b"\n"):
        data += b"\n"
    if not data.isascii():
        return None
    b = np.frombuffer(data, np.uint8)
    ctrl = np.flatnonzero(b < 32)  # tab, LF and CRLF only: other control bytes split lines or are not text
    code = b[ctrl]
    nl = ctrl[code == 10]
    if len(nl) + np.count_nonzero(code == 9) != len(ctrl):
        cr = ctrl[code == 13]
        if len(nl) + np.count_nonzero(code == 9) + len(cr) != len(ctrl) or (b[cr + 1] != 10).any():
            return None
    in_tok = (b > 32) & (b != 44)
    # token starts and ends (the byte after its last), dots and exponent markers in byte order: within a
    # token the event after a dot is its exponent marker or its end, after an exponent marker its end
    marks = np.empty(len(b), bool)
    marks[0] = in_tok[0]
    np.not_equal(in_tok[1:], in_tok[:-1], out=marks[1:])
    marks |= b == 46
    has_e = b"e" in data or b"E" in data
    if has_e:
        marks |= (b | 32) == 101
    ev = np.flatnonzero(marks)
    tok = in_tok[ev]
    is_start = tok & ((ev == 0) | ~in_tok[ev - 1])
    is_end = ~tok
    byte = b[ev]
    start = ev[is_start]
    end = ev[is_end]
    per_line = np.diff(np.searchsorted(start, nl), prepend=0)
    data_lines = np.flatnonzero(per_line)
    if not len(data_lines):
        return None
    k = int(per_line[data_lines[0]])
    if k not in counts or (per_line[data_lines] != k).any():
        return None
    dot_ev = np.flatnonzero(byte == 46)
    exp_ev = np.flatnonzero((byte | 32) == 101) if has_e else np.zeros(0, np.int64)
    if (byte[dot_ev + 1] == 46).any() or (tok[exp_ev + 1]).any():
        return None
    n = len(start)
    tok_of_ev = np.cumsum(is_start.view(np.int8), dtype=np.int32) - 1
    frac = np.zeros(n, np.int64)
    has_dot = np.zeros(n, bool)
    has_exp = np.zeros(n, bool)
    frac[tok_of_ev[dot_ev]] = ev[dot_ev + 1] - ev[dot_ev] - 1
    has_dot[tok_of_ev[dot_ev]] = True
    has_exp[tok_of_ev[exp_ev]] = True
    # a mantissa needs a digit: "." or "e5" or ".e5" would vanish from the integers
    first = b[start]
    signed = (first == 45) | (first == 43)
    mant_end = end.copy()
    mant_end[tok_of_ev[exp_ev]] = ev[exp_ev]
    if (mant_end - start - has_dot - signed < 1).any():
        return None
    exp_neg = b[ev[exp_ev] + 1] == 45
    exp_signed = exp_neg | (b[ev[exp_ev] + 1] == 43)
    # signs become blanks too (uint64 parsing takes none): each must open a token or an exponent
    if np.count_nonzero(b == 45) + np.count_nonzero(b == 43) != np.count_nonzero(signed) + np.count_nonzero(exp_signed):
        return None
    try:
        ints = np.fromstring(data.translate(_TO_INTEGERS, b"."), dtype=np.uint64, sep=" ")
    except ValueError:
        return None
    if len(ints) != n + len(exp_ev):  # an exponent is the integer after its mantissa
        return None
    exp = np.zeros(n, np.int64)
    if len(exp_ev):
        slot = np.arange(n) + np.cumsum(has_exp.view(np.int8), dtype=np.int64) - has_exp
        mag = ints[slot]
        e = ints[slot[has_exp] + 1]
        wide_e = e > 100_000  # keeps exp - frac far from overflow
        e = np.minimum(e, 100_000).astype(np.int64)
        exp[has_exp] = np.where(exp_neg, -e, e)
    else:
        mag = ints
    wide = mag == _UINT64_MAX  # numpy parks an overflow at the maximum
    if len(exp_ev):
        wide[has_exp] |= wide_e
    shape = (n // k, k)
    scan = Scan(
        mag.reshape(shape), frac.reshape(shape), exp.reshape(shape), (first == 45).reshape(shape),
        ~(has_dot | has_exp).reshape(shape), wide.reshape(shape), start.reshape(shape), end.reshape(shape), data,
    )
    return scan, data_lines


def _two_product_err(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Exact ``a * b - p`` for ``p = fl(a * b)`` (Dekker, no fused multiply-add needed)."""
    t = _SPLIT * a
    ah = t - (t - a)
    al = a - ah
    t = _SPLIT * b
    bh = t - (t - b)
    bl = b - bh
    return ((ah * bh - p) + ah * bl + al * bh) + al * bl


def decimals_to_float(a: np.ndarray, e10: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Correctly rounded float64 of ``a * 10**e10`` (1-D, ``a`` uint64): (values, mask of those left undecided).

    Exact operands and one rounding where ``a`` fits 53 bits (Clinger's fast
    path); otherwise, for 10**-44 <= 10**e10 < 1, the quotient by the exact
    power of ten (a double-double) is corrected with its remainder and taken only
    where it is provably the nearest double (never within 2**-40 ulp of a tie).
    """
    out = np.zeros(len(a))
    todo = np.ones(len(a), bool)
    exact_a = a < 2**53
    m = (e10 >= -22) & (e10 <= 0) & (exact_a | (e10 == 0))
    out[m] = a[m] / _POW10_HI[-e10[m]]
    todo[m] = False
    m = (e10 > 0) & (e10 <= 22) & exact_a
    out[m] = a[m] * _POW10_HI[e10[m]]
    todo[m] = False
    m = todo & (e10 < 0) & (e10 >= -44) & (a <= _UINT64_SAFE)
    if m.any():
        am = a[m]
        ph, pl = _POW10_HI[-e10[m]], _POW10_LO[-e10[m]]
        hi = am.astype(np.float64)
        lo = (am - hi.astype(np.uint64)).view(np.int64).astype(np.float64)  # hi + lo == am exactly
        q = hi / ph
        p1 = q * ph
        p2 = q * pl
        r = (hi - p1) - _two_product_err(q, ph, p1) + lo - p2 - _two_product_err(q, pl, p2)  # am - q * 10**k
        c = r / ph  # value - q, to a few 2**-53 ulp(q)
        y = q + c
        d = c - (y - q)  # value - y, as accurately
        below = np.nextafter(y, 0.0)
        ok = np.abs(d) < (0.5 - 2.0**-40) * (y - below)  # the gap below y is the smaller one
        idx = np.flatnonzero(m)
        out[idx[ok]] = y[ok]
        todo[idx[ok]] = False
    return out, todo
