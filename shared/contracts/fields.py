"""Field types the contracts share."""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import AfterValidator


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number")
    return value


FiniteFloat = Annotated[float, AfterValidator(_finite)]
"""A float that is not NaN or infinite: what a peer sends for a pixel or a velocity is checked, not trusted."""
