"""Numbers on their way out to JSON, which has no infinity or NaN."""

from __future__ import annotations

import math
from numbers import Real


def finite_or_none(value: object) -> float | None:
    """``value`` as a float if it is a finite real number (numpy's too), else None — JSON's
    ``null`` (an undetermined condition number, the distance when no region is in reach)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        return None
    v = float(value)
    return v if math.isfinite(v) else None
