"""Vectorised scan of plain numeric text: every token of a block as an exact decimal, rounded like ``float()``.

A block of lines holding only numbers (digits, sign, dot, exponent; blanks or
commas between them, the same count on every line) is tokenised with a few
numpy passes over its bytes: one for the usual layout (a single blank, tab or
comma between numbers, no blank lines), where every byte outside a number ends
a token, a general scan of token starts and ends for any other whitespace.
The digits of all tokens are then parsed at once as integers (dot removed,
signs and exponent markers turned into blanks), so a token is
``(-1)**neg * mag * 10**(exp - frac)`` exactly. :func:`decimals_to_float`
rounds those to the nearest double, bit for bit what ``float()`` gives; the few
it cannot prove are left to ``float()``. Anything else in a block (a comment,
a letter, a malformed number, differing column counts) makes :func:`scan_block`
return None, so the strict per-row reader of :mod:`vio.datasets.table` decides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vio.exactfloat import two_product_err

__all__ = ["Scan", "decimals_to_float", "scan_block"]

#: Commas, exponent markers and signs become blanks and dots vanish: "-1.5e-3" -> " 15  3", two integers.
_TO_INTEGERS = bytes.maketrans(b",eE+-", b"     ")
_UINT64_MAX = np.iinfo(np.uint64).max
_UINT64_SAFE = np.uint64(2**64 - 2**11)  # the largest uint64 whose nearest double converts back
_POW10_HI = np.array([float(10**k) for k in range(45)])  # 10**k == hi + lo exactly for k <= 44
_POW10_LO = np.array([float(10**k - int(float(10**k))) for k in range(45)])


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


#: 1 for the bytes that end a token or mark one (blank, tab, comma, LF; dot, exponent) and for every byte
#: that cannot be in a plain number; 0 for digits and signs.
_EVENTS = bytes(0 if c in b"0123456789+-" else 1 for c in range(256))
#: The event bytes a regular block may hold (all its other bytes are digits and signs).
_ALLOWED_EVENTS = np.zeros(256, bool)
_ALLOWED_EVENTS[list(b" \t,\n.eE")] = True


def _scan_regular(data: bytes, counts: tuple[int, ...]) -> tuple[Scan, np.ndarray] | None:
    """:func:`scan_block` for the usual layout (one blank, tab or comma between tokens, none at line ends,
    LF endings, no blank lines): every byte that is not part of a number ends a token, so the tokens
    follow from one pass over the bytes. None for any other layout or a malformed number."""
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n")  # a lone CR stays and is refused below
    b = np.frombuffer(data, np.uint8)
    ev = np.flatnonzero(np.frombuffer(data.translate(_EVENTS), bool))  # in byte order
    byte = b[ev]
    if not _ALLOWED_EVENTS[byte].all():
        return None
    is_end = byte <= 44  # blank, tab, comma, LF
    ends = ev[is_end]
    is_nl = byte[is_end] == 10
    n = len(ends)
    k = int(np.argmax(is_nl)) + 1  # tokens on the first line
    if k not in counts or n % k:
        return None
    rows = is_nl.reshape(-1, k)
    if not rows[:, -1].all() or rows[:, :-1].any():
        return None  # a line with another count of tokens
    if ends[0] == 0 or (np.diff(ends) < 2).any():
        return None  # an empty token: separators in a row, at a line end, or a blank line
    start = np.empty(n, np.int64)
    start[0] = 0
    start[1:] = ends[:-1] + 1
    inner = np.flatnonzero(~is_end)  # dots and exponent markers; the block ends with LF, so an event follows
    tok = np.cumsum(is_end, dtype=np.int32)[inner]
    kind, nxt = byte[inner], byte[inner + 1]
    gap = ev[inner + 1] - ev[inner] - 1  # bytes up to the next mark or end
    dot = kind == 46
    ex = ~dot
    if (nxt == 46).any() or (ex & (nxt > 46)).any():
        return None  # "1.2.3", "1e5.3", "1e5e3"
    frac = np.zeros(n, np.int64)
    frac[tok[dot]] = gap[dot]
    has_dot = np.zeros(n, bool)
    has_dot[tok[dot]] = True
    exp_tok = tok[ex]
    has_exp = np.zeros(n, bool)
    has_exp[exp_tok] = True
    exp_pos = ev[inner[ex]]
    exp_signed = (b[exp_pos + 1] == 45) | (b[exp_pos + 1] == 43)
    if (gap[ex] - exp_signed < 1).any():
        return None  # "1e", "1e-"
    scan = _digits_scan(data, b, k, start, ends, exp_tok, exp_pos, frac, has_dot, has_exp)
    return None if scan is None else (scan, np.arange(n // k))


def _digits_scan(data: bytes, b: np.ndarray, k: int, start: np.ndarray, end: np.ndarray, exp_tok: np.ndarray,
                 exp_pos: np.ndarray, frac: np.ndarray, has_dot: np.ndarray, has_exp: np.ndarray) -> Scan | None:
    """The :class:`Scan` of tokens ``data[start:end]`` (rows of ``k``) once their marks are known: token
    ``exp_tok[j]`` has its exponent marker at byte ``exp_pos[j]``. Both scanners end here; None for a number
    without mantissa digits or with a sign anywhere but at its start or its exponent's."""
    n = len(start)
    first = b[start]
    signed = (first == 45) | (first == 43)
    mant_end = end.copy()
    mant_end[exp_tok] = exp_pos
    if (mant_end - start - has_dot - signed < 1).any():
        return None  # no digit before the exponent: ".", "-", "e5", ".e5" would vanish from the integers
    exp_neg = b[exp_pos + 1] == 45
    exp_signed = exp_neg | (b[exp_pos + 1] == 43)
    # signs become blanks too (uint64 parsing takes none): each must open a token or an exponent
    if np.count_nonzero(b == 45) + np.count_nonzero(b == 43) != np.count_nonzero(signed) + np.count_nonzero(exp_signed):
        return None  # a sign inside a number: "5-3", "--5", "5-"
    try:
        ints = np.fromstring(data.translate(_TO_INTEGERS, b"."), dtype=np.uint64, sep=" ")
    except ValueError:
        return None
    if len(ints) != n + len(exp_tok):  # an exponent is the integer after its mantissa
        return None
    return _scan_of(ints, n, k, frac, has_dot, has_exp, exp_neg, first == 45, start, end, data)


def _scan_of(ints, n, k, frac, has_dot, has_exp, exp_neg, neg, start, end, data) -> Scan:
    """The :class:`Scan` of ``n`` tokens in rows of ``k`` from the integers of their digits (mantissa, then
    the exponent where ``has_exp``) and the per-token facts found by the scanners."""
    exp = np.zeros(n, np.int64)
    wide = np.zeros(n, bool)
    if has_exp.any():
        slot = np.arange(n) + np.cumsum(has_exp, dtype=np.int64) - has_exp
        mag = ints[slot]
        e = ints[slot[has_exp] + 1]
        wide[has_exp] = e > 100_000  # keeps exp - frac far from overflow
        e = np.minimum(e, 100_000).astype(np.int64)
        exp[has_exp] = np.where(exp_neg, -e, e)
    else:
        mag = ints
    wide |= mag == _UINT64_MAX  # numpy parks an overflow at the maximum
    shape = (n // k, k)
    return Scan(
        mag.reshape(shape), frac.reshape(shape), exp.reshape(shape), neg.reshape(shape),
        ~(has_dot | has_exp).reshape(shape), wide.reshape(shape), start.reshape(shape), end.reshape(shape), data,
    )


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
    found = _scan_regular(data, counts)
    if found is not None:
        return found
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
    scan = _digits_scan(data, b, k, start, end, tok_of_ev[exp_ev], ev[exp_ev], frac, has_dot, has_exp)
    return None if scan is None else (scan, data_lines)


def decimals_to_float(a: np.ndarray, e10: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Correctly rounded float64 of ``a * 10**e10`` (1-D, ``a`` uint64): (values, mask of those left undecided).

    Exact operands and one rounding where ``a`` fits 53 bits (Clinger's fast
    path); otherwise, for 10**-44 <= 10**e10 < 1, the quotient by the exact
    power of ten (a double-double) is corrected with its remainder and taken only
    where it is provably the nearest double (never within 2**-40 ulp of a tie).
    """
    k = np.clip(-e10, 0, 44)
    ph = np.take(_POW10_HI, k)
    hi = a.astype(np.float64)
    out = hi / ph  # one rounding of exact operands where a < 2**53 and k <= 22 (Clinger); e10 == 0: a rounded
    todo = (e10 != 0) & ((a >= 2**53) | (k > 22) | (e10 > 0))
    up = todo & (e10 > 0) & (e10 <= 22) & (a < 2**53)
    if up.any():
        out[up] = hi[up] * _POW10_HI[e10[up]]
        todo[up] = False
    m = np.flatnonzero(todo & (e10 < 0) & (e10 >= -44) & (a <= _UINT64_SAFE))
    if len(m):
        am, hm, km, ph = a[m], hi[m], k[m], ph[m]
        lo = (am - hm.astype(np.uint64)).view(np.int64).astype(np.float64)  # hm + lo == am exactly
        q = out[m]
        p1 = q * ph
        r = (hm - p1) - two_product_err(q, ph, p1) + lo  # am - q * 10**k, where 10**k == ph (k <= 22)
        if (km > 22).any():
            pl = np.take(_POW10_LO, km)
            p2 = q * pl
            r -= p2 + two_product_err(q, pl, p2)
        c = r / ph  # value - q, to a few 2**-53 ulp(q)
        y = q + c
        d = c - (y - q)  # value - y, as accurately
        below = np.nextafter(y, 0.0)
        ok = np.abs(d) < (0.5 - 2.0**-40) * (y - below)  # the gap below y is the smaller one
        out[m[ok]] = y[ok]
        todo[m[ok]] = False
    return out, todo
