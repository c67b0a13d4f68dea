"""User-facing warnings, routed through :mod:`logging` (logger ``vio``).

Library code calls :func:`warn`; the CLI configures the handler. Each warning
carries a suggested action where one exists.
"""

from __future__ import annotations

import logging

logger = logging.getLogger("vio")


def warn(message: str) -> None:
    """Emit one user-facing warning line."""
    logger.warning(message)
