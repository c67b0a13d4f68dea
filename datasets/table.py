"""Strict, fast reading of numeric text tables (EuRoC csv, TUM, KITTI).

One reader for every text format we ingest, so every format gets the same
behaviour: LF and CRLF line endings, surrounding whitespace trimmed, ``#``
comment/header lines skipped, comma- or whitespace-separated columns, and a
one-line :class:`~vio.errors.DatasetError` naming the file and the 1-based line
for a wrong column count, a non-number, or NaN/inf.

Timestamps are parsed exactly into int64 nanoseconds, never through float
seconds (``1403715273.262142976`` -> ``1403715273262142976``).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from vio.errors import DatasetError

_WS = re.compile(r"[\s,]+")


@dataclass(frozen=True)
class Table:
    """Rows of a text table as string tokens.

    Attributes:
        path: the file read.
        rows: one token list per data row.
        line_numbers: (N,) 1-based line number of each row in the file.
        header: tokens of the last ``#`` line before the first row (or None).
    """

    path: Path
    rows: list[list[str]]
    line_numbers: np.ndarray
    header: list[str] | None

    def __len__(self) -> int:
        return len(self.rows)


def read_text_file(path: Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; DatasetError (naming ``what``) if missing, a folder, unreadable or binary."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(path, f"{what} not found") from None
    except IsADirectoryError:
        raise DatasetError(path, f"is a folder, expected a {what}") from None
    except OSError as err:
        raise DatasetError(path, f"cannot read: {err.strerror}") from err
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise DatasetError(path, f"not a text file (byte {err.start} is not UTF-8)") from err


def read_table(path: str | Path, ncols: int | tuple[int, ...], *, allow_empty: bool = False) -> Table:
    """Read a table whose rows all have one of the column counts ``ncols``.

    Raises DatasetError for a missing/unreadable file, an empty table (unless
    ``allow_empty``) or a row with another column count.
    """
    path = Path(path)
    counts = (ncols,) if isinstance(ncols, int) else tuple(ncols)
    text = read_text_file(path)
    rows: list[list[str]] = []
    lines: list[int] = []
    header: list[str] | None = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#") or s.startswith("%"):
            if not rows:
                header = [h.strip() for h in _WS.split(s.lstrip("#%").strip()) if h.strip()]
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
    if not allow_nonfinite:
        bad = ~np.isfinite(arr)
        if bad.any():
            i = int(np.argmax(bad.any(axis=1)))
            count = int(bad.any(axis=1).sum())
            raise DatasetError(
                table.path, f"NaN or inf value ({count} row(s) affected, first here)", row=int(table.line_numbers[i])
            )
    return arr


def int_ns_column(table: Table, col: int = 0) -> np.ndarray:
    """Parse an integer-nanosecond timestamp column exactly as int64, shape (N,)."""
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
    try:
        d = Decimal(token)
    except InvalidOperation:
        raise ValueError(token) from None
    if not d.is_finite():
        raise ValueError(token)
    return int((d * 1_000_000_000).to_integral_value())


def seconds_column_ns(table: Table, col: int = 0) -> np.ndarray:
    """Parse a seconds column (TUM) exactly into int64 nanoseconds, shape (N,)."""
    out = np.empty(len(table), dtype=np.int64)
    for i, r in enumerate(table.rows):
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
