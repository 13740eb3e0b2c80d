"""Statistics over replicated runs (noise seeds): mean, spread and a 95% confidence interval.

A metric that depends on noise is one draw of a random variable; a claim about it is made on the
mean over seeds, with the sample standard deviation and a 95% interval for that mean. The rule:

* A signed quantity (an estimate's mean, a drift, isolation in dB): Student's t interval,
  ``mean ± t(0.975, n - 1) s / sqrt(n)`` (``interval = "t"``).
* A strictly positive quantity (an rms or peak value, a paired ratio ``reference / variant``;
  ``positive=True``): the interval is computed on the logs, so it stays positive. With ``y = log x``,
  its mean ``m`` and variance ``s2``, the interval of the mean of ``x`` is Cox's for a log-normal
  mean with Student's t, ``exp(m + s2 / 2 ± t(0.975, n - 1) sqrt(s2 / n + s2^2 / (2 (n - 1))))``
  (``interval = "log"``). The plain t-interval of the logs, exponentiated, would be an interval of the
  geometric mean, not of the mean shown beside it: on log-normal samples (sigma 0.5) of 16 it covers
  the mean 84% of the time, Cox's 95% (``test_seeds.py``). A quantity with a zero among its values
  gets the t interval, its lower end clipped at 0.
* Either way, a sample of 8 or more that a Shapiro-Wilk test finds not near-normal (p < 0.05; for a
  positive quantity, its logs) gets the BCa bootstrap interval of the mean instead (positive for
  positive values: every resampled mean is) (``interval = "bootstrap"``).
* Fewer than :data:`MIN_SEEDS` values cannot be tested for normality and rest on the assumption:
  studies warn below that many seeds.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
MIN_SEEDS = 8
"""Seeds below which a study warns that its intervals are unreliable (normality cannot be tested)."""


NORMALITY_P = 0.05
"""Shapiro-Wilk p-value below which a sample is taken as not near-normal (and bootstrapped)."""
BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_SEED = 0
"""The bootstrap's generator is seeded: a summary is a function of its values."""


@dataclass(frozen=True)
class Summary:
    """``n`` values: their mean, sample standard deviation (ddof = 1) and a 95% interval of the mean.

    ``interval`` says which (the module's rule): ``"t"`` (Student t), ``"log"`` (computed on the logs of
    a positive quantity), ``"bootstrap"`` (BCa, for a sample of 8 or more that a Shapiro-Wilk test finds
    not near-normal, p < 0.05), ``"exact"`` or ``"none"``. ``exact``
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


def summarize(
    values: Iterable[float | None], exact: bool = False, interval: str = "auto", positive: bool = False
) -> Summary:
    """Summary of the finite values among ``values`` (None and NaN are left out and not counted).

    ``interval``: ``"t"`` (the parametric interval: t, or on the logs for a positive quantity),
    ``"bootstrap"`` or ``"auto"`` (bootstrap where the values, or for a positive quantity their logs, are
    not :func:`near_normal`, else parametric). ``positive``: the quantity is never negative (the module's
    rule).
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
    logs = [math.log(x) for x in xs] if positive and min(xs) > 0 else None
    if interval == "bootstrap" or (interval == "auto" and not near_normal(xs if logs is None else logs)):
        low, high = _bootstrap(xs)
        if math.isfinite(low) and math.isfinite(high):
            return Summary(n, mean, std, low, high, interval="bootstrap")
    t = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1))
    if logs is not None:
        m = math.fsum(logs) / n
        s2 = math.fsum((y - m) ** 2 for y in logs) / (n - 1)
        if s2 == 0.0:  # no spread (the logs of equal values): the interval is the value
            return Summary(n, mean, std, mean, mean, interval="log")
        half = t * math.sqrt(s2 / n + s2 * s2 / (2 * (n - 1)))
        return Summary(n, mean, std, _exp(m + s2 / 2 - half), _exp(m + s2 / 2 + half), interval="log")
    half = t * std / math.sqrt(n)
    low = max(0.0, mean - half) if positive else mean - half
    return Summary(n, mean, std, low, mean + half)


def _exp(x: float) -> float:
    """exp(x), inf where it overflows (two values decades apart give an unbounded interval)."""
    return math.exp(x) if x < 709.0 else math.inf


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
