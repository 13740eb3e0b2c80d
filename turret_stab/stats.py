"""Statistics over replicated runs (noise seeds): mean, spread and a 95% confidence interval.

A metric that depends on noise is one draw of a random variable; a claim about it is made on the
mean over seeds, with the sample standard deviation and a Student-t interval for the mean.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

CONFIDENCE = 0.95


NORMALITY_P = 0.05
"""Shapiro-Wilk p-value below which a sample is taken as not near-normal (and bootstrapped)."""
BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_SEED = 0
"""The bootstrap's generator is seeded: a summary is a function of its values."""


@dataclass(frozen=True)
class Summary:
    """``n`` values: their mean, sample standard deviation (ddof = 1) and a 95% interval of the mean.

    ``interval`` says which: ``"t"`` (Student t), ``"bootstrap"`` (BCa, for a sample of 8 or more
    that a Shapiro-Wilk test finds not near-normal, p < 0.05), ``"exact"`` or ``"none"``. ``exact``
    marks a deterministic quantity (a noise-free run: every seed gives the same value), whose spread
    is 0 and whose interval is the value itself. With one value of a random quantity the spread and
    interval are unknown (NaN).
    """

    n: int
    mean: float
    std: float
    ci95_low: float
    ci95_high: float
    exact: bool = False
    interval: str = "t"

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


def near_normal(xs: list[float]) -> bool:
    """True unless a Shapiro-Wilk test rejects normality at :data:`NORMALITY_P` (8 to 5000 values;
    fewer cannot tell, more are covered by the central limit theorem)."""
    if not 8 <= len(xs) <= 5000 or max(xs) == min(xs):
        return True
    return float(stats.shapiro(xs).pvalue) >= NORMALITY_P


def summarize(values: Iterable[float | None], exact: bool = False, interval: str = "auto") -> Summary:
    """Summary of the finite values among ``values`` (None and NaN are left out and not counted).

    ``interval``: ``"t"``, ``"bootstrap"`` or ``"auto"`` (bootstrap where the values are not
    :func:`near_normal`, else t).
    """
    if interval not in ("auto", "t", "bootstrap"):
        raise ValueError(f"interval: expected auto, t or bootstrap (got {interval!r})")
    xs = [float(v) for v in values if v is not None and math.isfinite(v)]
    n = len(xs)
    if n == 0:
        return Summary(0, math.nan, math.nan, math.nan, math.nan, exact, "exact" if exact else "none")
    mean = math.fsum(xs) / n
    if exact:
        return Summary(n, mean, 0.0, mean, mean, True, "exact")
    if n == 1:
        return Summary(1, mean, math.nan, math.nan, math.nan, interval="none")
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1))
    if interval == "bootstrap" or (interval == "auto" and not near_normal(xs)):
        low, high = _bootstrap(xs)
        if math.isfinite(low) and math.isfinite(high):
            return Summary(n, mean, std, low, high, interval="bootstrap")
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * std / math.sqrt(n)
    return Summary(n, mean, std, mean - half, mean + half)


def _bootstrap(xs: list[float]) -> tuple[float, float]:
    """The BCa bootstrap 95% interval of the mean (NaN when the sample is degenerate)."""
    if max(xs) == min(xs):
        return math.nan, math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a degenerate resample gives NaN, handled by the caller
        result = stats.bootstrap(
            (np.asarray(xs),), np.mean, confidence_level=CONFIDENCE, n_resamples=BOOTSTRAP_RESAMPLES,
            method="BCa", rng=np.random.default_rng(BOOTSTRAP_SEED),
        )  # fmt: skip
    return float(result.confidence_interval.low), float(result.confidence_interval.high)
