"""CSV text of numeric columns built with numpy: integers and fixed-point decimals, exact.

Formatting a million numbers one by one in Python takes longer than the whole
evaluation of a 100 000-pose pair; here each column becomes a matrix of ASCII
digits at once and the rows are cut out of one byte matrix. Every field is
exactly what Python prints: ``'%d' % m`` for integers, ``'%.9f' % v`` for
floats (the exact binary value rounded half to even), and nanoseconds as seconds
with 9 decimals, so the result equals
:func:`python_rows`, the per-row reference, which also takes the values this
path cannot (non-finite, ``|v| >= 2**53 / 10**9``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vio.exactfloat import two_product_err

__all__ = ["FLOAT_FORMAT", "csv_rows", "python_rows"]

DECIMALS = 9
FLOAT_FORMAT = f"%.{DECIMALS}f"
_SCALE = 10.0**DECIMALS
_LIMIT = 2.0**53  # below it v * 10**9 has an ulp <= 1: the rounding below is exact
_TRIPLES = np.frombuffer("".join(f"{k:03d}" for k in range(1000)).encode(), np.uint8).reshape(1000, 3)
_POW10 = np.array([10**k for k in range(1, 19)], dtype=np.int64)


def _scaled(v: np.ndarray) -> np.ndarray:
    """(N,) int64 ``|v| * 10**9`` rounded half to even from the exact product (``|v| * 10**9 < 2**53``)."""
    a = np.abs(v)
    p = a * _SCALE
    m = np.rint(p)  # half to even, right unless p sits exactly half-way and the product was rounded onto it
    half = np.flatnonzero(np.abs(p - m) == 0.5)
    if len(half):
        d = p[half] - m[half]
        err = two_product_err(a[half], _SCALE, p[half])  # the exact product is p + err, just off the half
        m[half] += ((d > 0) & (err > 0)).astype(np.float64) - ((d < 0) & (err < 0)).astype(np.float64)
    return m.astype(np.int64)


def _digits(m: np.ndarray, width: int) -> np.ndarray:
    """(N, width) ASCII digits of (N,) non-negative int64 ``m``, right-aligned and zero-padded."""
    k = -(-width // 3)
    groups = np.empty((len(m), k), np.int64)  # base-1000 digits, most significant first
    x = m
    for c in range(k - 1, -1, -1):
        q = x // 1000  # (np.divmod is several times slower than the two operations)
        groups[:, c] = x - 1000 * q
        x = q
    return np.take(_TRIPLES, groups, axis=0).reshape(len(m), 3 * k)[:, 3 * k - width:]


def _ndigits(m: np.ndarray) -> np.ndarray:
    """(N,) decimal digit counts of (N,) non-negative int64 ``m`` (1 for 0)."""
    return np.searchsorted(_POW10, m, side="right") + 1


def _put(out: np.ndarray, mask: np.ndarray, neg: np.ndarray, m: np.ndarray, decimals: int) -> None:
    """Write ``[-]m / 10**decimals`` in fixed point into the byte columns ``out`` (N, W), right-aligned
    after a sign slot, and mark its text in ``mask`` (the same shape)."""
    width = out.shape[1] - 1 - (decimals > 0)  # digits
    digits = _digits(m, width)
    out[:, 1 : 1 + width - decimals] = digits[:, : width - decimals]
    if decimals:
        out[:, 1 + width - decimals] = ord(".")
        out[:, 2 + width - decimals:] = digits[:, width - decimals:]
    first = (width - decimals + 1) - np.maximum(_ndigits(m) - decimals, 1) - neg
    rows = np.flatnonzero(neg)
    out[rows, first[rows]] = ord("-")
    np.greater_equal(np.arange(out.shape[1]), first[:, None], out=mask)


def csv_rows(columns: Sequence[np.ndarray], kinds: str) -> str | None:
    """The rows of ``columns`` ((N,) arrays), comma separated, each line ending with a newline.

    ``kinds`` has one letter per column: ``d`` int64 as ``%d``, ``f`` float as
    ``%.9f``, ``s`` int64 nanoseconds as seconds with 9 decimals. None when a
    value is out of the exact range (then use :func:`python_rows`).
    """
    n = len(columns[0]) if len(columns) else 0
    if not n:
        return ""
    fields = []  # (sign, magnitude, decimals, width in bytes) per column
    for col, kind in zip(columns, kinds):
        if kind == "f":
            v = np.asarray(col, dtype=np.float64)
            if not (np.abs(v) * _SCALE < _LIMIT).all():  # also refuses NaN and inf
                return None
            neg, m = np.signbit(v), _scaled(v)
        else:
            x = np.asarray(col, dtype=np.int64)
            if x.min() == np.iinfo(np.int64).min:
                return None
            neg, m = x < 0, np.abs(x)
        d = DECIMALS if kind in "fs" else 0
        digits = max(int(_ndigits(m.max()[None])[0]), d + 1)
        fields.append((neg, m, d, 1 + digits + (d > 0)))
    out = np.empty((n, sum(f[3] + 1 for f in fields)), np.uint8)
    mask = np.empty(out.shape, bool)
    off = 0
    for neg, m, d, w in fields:
        _put(out[:, off : off + w], mask[:, off : off + w], neg, m, d)
        out[:, off + w] = ord(",")
        mask[:, off + w] = True
        off += w + 1
    out[:, -1] = ord("\n")
    return out[mask].tobytes().decode("ascii")


def python_rows(columns: Sequence[np.ndarray], kinds: str) -> str:
    """:func:`csv_rows` one value at a time with Python's own formatting (any value)."""
    fmt, values = [], []
    for col, kind in zip(columns, kinds):
        if kind == "f":
            fmt.append(FLOAT_FORMAT)
            values.append(np.asarray(col, dtype=np.float64).tolist())
        elif kind == "s":
            x = np.asarray(col, dtype=np.int64)
            fmt.append("%s%d.%09d")
            s, ns = np.divmod(np.abs(x), 10**DECIMALS)
            values += [np.where(x < 0, "-", "").tolist(), s.tolist(), ns.tolist()]
        else:
            fmt.append("%d")
            values.append(np.asarray(col, dtype=np.int64).tolist())
    return "".join(map((",".join(fmt) + "\n").__mod__, zip(*values)))
