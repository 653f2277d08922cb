"""Numbers in the tables helijax writes (report.md, sweep and MPC tables): one rule for a missing value."""

from __future__ import annotations

DASH = "–"  # a value that does not exist (no rollout long enough, no validation split, not measured)


def num(value, digits: int = 2, suffix: str = "", scale: float = 1.0) -> str:
    """``value × scale`` with ``digits`` decimals and ``suffix``, or :data:`DASH` where it is None."""
    return DASH if value is None else f"{scale * value:.{digits}f}{suffix}"
