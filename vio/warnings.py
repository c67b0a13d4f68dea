"""User-facing warnings, routed through :mod:`logging` (logger ``vio``).

Library code calls :func:`warn`; the CLI configures the handler. Each warning
carries a suggested action where one exists.
"""

from __future__ import annotations

import logging

logger = logging.getLogger("vio")


def warn(message: str, t_ns: int | None = None) -> None:
    """Emit one user-facing warning line; ``t_ns``: the data time it refers to [ns], when there is one
    (the run's health record keeps it)."""
    logger.warning(message, extra={"t_ns": None if t_ns is None else int(t_ns)})
