"""Wilson score interval for a binomial success rate (the 95% intervals of the eval tables)."""
from __future__ import annotations

import math


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """(low, high) of the Wilson score interval; z = 1.96 gives 95%. (0, 1) when trials == 0."""
    if trials <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= trials:
        raise ValueError(f"successes={successes} outside [0, trials={trials}]")
    p = successes / trials
    denom = 1.0 + z * z / trials
    center = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    low = 0.0 if successes == 0 else max(0.0, center - half)  # exact ends, not 1e-17 of rounding
    high = 1.0 if successes == trials else min(1.0, center + half)
    return low, high
