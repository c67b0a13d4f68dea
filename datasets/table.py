"""Strict, fast reading of numeric text tables (EuRoC csv, TUM, KITTI).

One reader for every text format we ingest, so every format gets the same
behaviour: LF and CRLF line endings, surrounding whitespace trimmed, ``#``
comment/header lines skipped, comma- or whitespace-separated columns, and a
one-line :class:`~vio.errors.DatasetError` naming the file and the 1-based line
for a wrong column count, a non-number, or NaN/inf.

Timestamps are parsed exactly into int64 nanoseconds, never through float
seconds (``1403715273.262142976`` -> ``1403715273262142976``).

Speed: a block of plain numbers (digits, sign, dot, exponent; the same column
count on every row) is tokenised at once with numpy and its numbers parsed as
integers (digits without the dot) plus a decimal exponent, then rounded to the
nearest double exactly as ``float()`` would (:mod:`vio.datasets.numscan`).
Anything else (a comment between rows, a letter, a malformed number, a wrong
column count) goes through the per-row reader, which gives the error naming
the line, so results and messages do not depend on which path ran.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vio.datasets.numscan import Scan, decimals_to_float, scan_block
from vio.errors import DatasetError

_WS = re.compile(r"[\s,]+")
_INT64_MAX = np.iinfo(np.int64).max
_POW10_INT = np.array([10**k for k in range(19)], dtype=np.int64)


class _Rows(Sequence):
    """Row ``i``'s tokens, cut from the scanned text only when asked for."""

    def __init__(self, scan: Scan) -> None:
        self._scan = scan

    def __len__(self) -> int:
        return self._scan.mag.shape[0]

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        i = range(len(self))[i]
        return [self._scan.token(i, c) for c in range(self._scan.mag.shape[1])]

    def __iter__(self) -> Iterator[list[str]]:
        return (self[i] for i in range(len(self)))


@dataclass(frozen=True)
class Table:
    """Rows of a text table as string tokens.

    Attributes:
        path: the file read.
        rows: one token list per data row (a sequence; built per row on access when scanned).
        line_numbers: (N,) 1-based line number of each row in the file.
        header: tokens of the last ``#`` line before the first row (or None).
        scan: the vectorised decimals of every token, or None (read row by row).
    """

    path: Path
    rows: Sequence[list[str]]
    line_numbers: np.ndarray
    header: list[str] | None
    scan: Scan | None = None

    def __len__(self) -> int:
        return len(self.rows)


def _read_bytes(path: Path, what: str = "file") -> bytes:
    """The bytes of a UTF-8 text file, BOM removed; DatasetError if missing, a folder, unreadable or binary."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(path, f"{what} not found") from None
    except IsADirectoryError:
        raise DatasetError(path, f"is a folder, expected a {what}") from None
    except OSError as err:
        raise DatasetError(path, f"cannot read: {err.strerror}") from err
    try:
        if not raw.isascii():
            raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise DatasetError(path, f"not a text file (byte {err.start} is not UTF-8)") from err
    return raw[3:] if raw.startswith(b"\xef\xbb\xbf") else raw


def read_text_file(path: Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; DatasetError (naming ``what``) if missing, a folder, unreadable or binary."""
    return _read_bytes(path, what).decode("utf-8")


def _header_tokens(s: str) -> list[str]:
    return [h.strip() for h in _WS.split(s.lstrip("#%").strip()) if h.strip()]


#: Characters str.splitlines breaks at besides LF and CRLF: a header holding one is left to the per-row reader.
_ODD_BREAKS = re.compile("[\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029]")


def _scan_table(path: Path, raw: bytes, counts: tuple[int, ...]) -> Table | None:
    """The table of ``raw`` by the vectorised scan, or None where the per-row reader must read it."""
    pos, skipped, header = 0, 0, None
    while pos < len(raw):  # leading comment and blank lines, one by one
        nxt = raw.find(b"\n", pos)
        stop = len(raw) if nxt < 0 else nxt + 1
        line = raw[pos:stop].decode("utf-8")
        body = line[:-2] if line.endswith("\r\n") else line.removesuffix("\n")
        if _ODD_BREAKS.search(body):
            return None
        s = line.strip()
        if s and not s.startswith(("#", "%")):
            break
        if s:
            header = _header_tokens(s)
        skipped += 1
        pos = stop
    found = scan_block(raw[pos:], counts) if pos < len(raw) else None
    if found is None:
        return None
    scan, lines = found
    return Table(path, _Rows(scan), lines + 1 + skipped, header, scan)


def read_table(path: str | Path, ncols: int | tuple[int, ...], *, allow_empty: bool = False) -> Table:
    """Read a table whose rows all have one of the column counts ``ncols``.

    Raises DatasetError for a missing/unreadable file, an empty table (unless
    ``allow_empty``) or a row with another column count.
    """
    path = Path(path)
    counts = (ncols,) if isinstance(ncols, int) else tuple(ncols)
    raw = _read_bytes(path)
    fast = _scan_table(path, raw, counts)
    if fast is not None:
        return fast
    text = raw.decode("utf-8")
    rows: list[list[str]] = []
    lines: list[int] = []
    header: list[str] | None = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#") or s.startswith("%"):
            if not rows:
                header = _header_tokens(s)
            continue
        tokens = s.replace(",", " ").split()
        if len(tokens) not in counts:
            want = " or ".join(str(c) for c in counts)
            raise DatasetError(path, f"expected {want} columns, found {len(tokens)}", row=lineno)
        rows.append(tokens)
        lines.append(lineno)
    if not rows and not allow_empty:
        raise DatasetError(path, "no data rows (empty file)")
    return Table(path, rows, np.asarray(lines, dtype=np.int64), header)


def float_columns(table: Table, cols: slice | list[int], *, allow_nonfinite: bool = False) -> np.ndarray:
    """Parse columns ``cols`` of every row as float64, shape (N, K).

    Raises DatasetError naming the line of the first non-number or (unless
    ``allow_nonfinite``) the first NaN/inf.
    """
    if table.scan is not None:
        arr = _scanned_floats(table.scan, cols)
    else:
        arr = _row_floats(table, cols)
    if not allow_nonfinite:
        bad = ~np.isfinite(arr)
        if bad.any():
            i = int(np.argmax(bad.any(axis=1)))
            count = int(bad.any(axis=1).sum())
            raise DatasetError(
                table.path, f"NaN or inf value ({count} row(s) affected, first here)", row=int(table.line_numbers[i])
            )
    return arr


def _scanned_floats(scan: Scan, cols: slice | list[int]) -> np.ndarray:
    """(N, K) float64 of the scanned columns ``cols``: nearest doubles, ``float()`` for the undecided few."""
    mag = scan.mag[:, cols]
    vals, todo = decimals_to_float(mag.ravel(), (scan.exp[:, cols] - scan.frac[:, cols]).ravel())
    np.negative(vals, out=vals, where=scan.neg[:, cols].ravel())
    todo |= scan.wide[:, cols].ravel()
    if todo.any():
        col_ids = np.arange(scan.mag.shape[1])[cols]
        for f in np.flatnonzero(todo).tolist():
            i, c = divmod(f, len(col_ids))
            vals[f] = float(scan.token(i, int(col_ids[c])))
    return vals.reshape(mag.shape)


def _row_floats(table: Table, cols: slice | list[int]) -> np.ndarray:
    picked = [r[cols] if isinstance(cols, slice) else [r[c] for c in cols] for r in table.rows]
    width = len(picked[0]) if picked else 0
    try:
        if any(len(r) != width for r in picked):
            raise ValueError("ragged")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            flat = np.fromstring(" ".join(" ".join(r) for r in picked), dtype=np.float64, sep=" ")
        if flat.size != width * len(picked):
            raise ValueError("not all numbers")
        arr = flat.reshape(len(picked), width)
    except ValueError:
        for i, r in enumerate(picked):
            for tok in r:
                try:
                    float(tok)
                except ValueError:
                    raise DatasetError(table.path, f"not a number: {tok!r}", row=int(table.line_numbers[i])) from None
        arr = np.array(picked, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr.reshape(len(picked), -1)
    return arr


def int_ns_column(table: Table, col: int = 0) -> np.ndarray:
    """Parse an integer-nanosecond timestamp column exactly as int64, shape (N,)."""
    sc = table.scan
    if sc is not None and (sc.plain[:, col] & (sc.mag[:, col] <= _INT64_MAX)).all():
        mag = sc.mag[:, col].astype(np.int64)
        return np.where(sc.neg[:, col], -mag, mag)
    out = np.empty(len(table), dtype=np.int64)
    for i, r in enumerate(table.rows):
        tok = r[col]
        try:
            out[i] = int(tok)
        except ValueError:
            raise DatasetError(
                table.path, f"timestamp {tok!r} is not an integer number of nanoseconds", row=int(table.line_numbers[i])
            ) from None
        except OverflowError:
            raise DatasetError(table.path, f"timestamp {tok!r} out of int64 range", row=int(table.line_numbers[i])) from None
    return out


def seconds_to_ns(token: str) -> int:
    """Exact conversion of a decimal seconds string ('1403715273.262142976', '1.4e9') to int ns.

    Digits beyond nanoseconds are rounded half to even. Raises ValueError for non-numbers.
    """
    if "e" not in token and "E" not in token:
        neg = token.startswith("-")
        body = token.lstrip("+-")
        whole, _, frac = body.partition(".")
        if (whole.isdigit() or whole == "") and (frac.isdigit() or frac == "") and (whole or frac):
            if len(frac) <= 9:
                ns = int(whole or "0") * 1_000_000_000 + int((frac + "000000000")[:9])
                return -ns if neg else ns
    from decimal import Decimal, InvalidOperation  # for the rare long or exponent stamps: ~10 ms to import

    try:
        d = Decimal(token)
    except InvalidOperation:
        raise ValueError(token) from None
    if not d.is_finite():
        raise ValueError(token)
    return int((d * 1_000_000_000).to_integral_value())


def seconds_column_ns(table: Table, col: int = 0) -> np.ndarray:
    """Parse a seconds column (TUM) exactly into int64 nanoseconds, shape (N,)."""
    sc = table.scan
    if sc is None:
        return _row_seconds_ns(table, col, range(len(table)), np.empty(len(table), dtype=np.int64))
    shift = np.clip(9 - sc.frac[:, col] + sc.exp[:, col], 0, 18)  # ns = mag * 10**shift when in range
    ok = ~sc.wide[:, col] & (shift == 9 - sc.frac[:, col] + sc.exp[:, col])
    ok &= sc.mag[:, col] <= (_INT64_MAX // _POW10_INT[shift]).astype(np.uint64)
    mag = np.where(ok, sc.mag[:, col], 0).astype(np.int64) * _POW10_INT[shift]
    out = np.where(sc.neg[:, col], -mag, mag)
    return _row_seconds_ns(table, col, np.flatnonzero(~ok).tolist(), out)


def _row_seconds_ns(table: Table, col: int, rows, out: np.ndarray) -> np.ndarray:
    """Fill ``out[i]`` for the row indices ``rows`` with :func:`seconds_to_ns`; the first bad one is an error."""
    for i in rows:
        r = table.rows[i]
        try:
            out[i] = seconds_to_ns(r[col])
        except (ValueError, OverflowError):
            raise DatasetError(table.path, f"timestamp {r[col]!r} is not a number of seconds", row=int(table.line_numbers[i])) from None
    return out


def ns_to_seconds_str(t_ns: int) -> str:
    """Format int ns as seconds with exactly 9 decimals ('1403715273.262142976')."""
    t_ns = int(t_ns)
    sign = "-" if t_ns < 0 else ""
    s, ns = divmod(abs(t_ns), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"
