"""Terminal progress bars for the CLI (tqdm), off when quiet or when stderr is not a terminal."""

from __future__ import annotations

from typing import Any


def progress_bar(desc: str, total: int | None = None, unit: str = "frame", quiet: bool = False) -> Any:
    """A tqdm bar on stderr; disabled with ``quiet`` and automatically on non-TTY streams (logs, CI)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=False, disable=True if quiet else None)
