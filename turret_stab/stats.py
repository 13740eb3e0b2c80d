"""Statistics over replicated runs (noise seeds): mean, spread and a 95% confidence interval.

A metric that depends on noise is one draw of a random variable; a claim about it is made on the
mean over seeds, with the sample standard deviation and a Student-t interval for the mean.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

from scipy import stats

CONFIDENCE = 0.95


@dataclass(frozen=True)
class Summary:
    """``n`` values: their mean, sample standard deviation (ddof = 1) and the 95% t-interval of the mean.

    ``exact`` marks a deterministic quantity (a noise-free run: every seed gives the same value),
    whose spread is 0 and whose interval is the value itself. With one value of a random quantity the
    spread and interval are unknown (NaN).
    """

    n: int
    mean: float
    std: float
    ci95_low: float
    ci95_high: float
    exact: bool = False

    def as_dict(self) -> dict:
        """JSON-ready: non-finite numbers as None."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}

    def format(self, scale: float = 1.0, digits: int = 3) -> str:
        """``mean ± std`` (times ``scale``), or the bare value for an exact one."""
        if self.n == 0:
            return "n/a"
        mean = f"{self.mean * scale:.{digits}g}"
        if self.exact or not math.isfinite(self.std):
            return mean
        return f"{mean} ± {self.std * scale:.2g}"


def summarize(values: Iterable[float | None], exact: bool = False) -> Summary:
    """Summary of the finite values among ``values`` (None and NaN are left out and not counted)."""
    xs = [float(v) for v in values if v is not None and math.isfinite(v)]
    n = len(xs)
    if n == 0:
        return Summary(0, math.nan, math.nan, math.nan, math.nan, exact)
    mean = math.fsum(xs) / n
    if exact:
        return Summary(n, mean, 0.0, mean, mean, True)
    if n == 1:
        return Summary(1, mean, math.nan, math.nan, math.nan)
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1))
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * std / math.sqrt(n)
    return Summary(n, mean, std, mean - half, mean + half)
