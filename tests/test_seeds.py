"""Statistics over noise seeds, and the paper's noisy claims as means over 8 seeds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import SCENARIOS, scenario
from scipy import stats as scipy_stats

from turret_stab import run
from turret_stab.stats import summarize
from turret_stab.study import load_study, run_study

PAPER_SEEDS = SCENARIOS / "studies" / "paper_seeds.toml"


def test_summary_is_the_sample_mean_std_and_student_t_interval():
    values = [0.9, 1.3, 1.1, None, 0.7, float("nan"), 1.6]
    s = summarize(values)
    xs = np.array([0.9, 1.3, 1.1, 0.7, 1.6])
    half = scipy_stats.t.ppf(0.975, 4) * np.std(xs, ddof=1) / math.sqrt(5)
    assert s.n == 5
    assert s.mean == pytest.approx(np.mean(xs), rel=1e-15)
    assert s.std == pytest.approx(np.std(xs, ddof=1), rel=1e-14)
    assert (s.ci95_low, s.ci95_high) == pytest.approx((np.mean(xs) - half, np.mean(xs) + half), rel=1e-14)
    assert half == pytest.approx(2.776445 * np.std(xs, ddof=1) / math.sqrt(5), rel=1e-6)  # t(0.975, 4) by table
    assert not s.exact

    def fields(x):
        return [x.n, x.mean, x.std, x.ci95_low, x.ci95_high, x.exact]

    nan = math.nan
    np.testing.assert_equal(fields(summarize([2.0])), [1, 2.0, nan, nan, nan, False])
    np.testing.assert_equal(fields(summarize([2.0, None], exact=True)), [1, 2.0, 0.0, 2.0, 2.0, True])
    np.testing.assert_equal(fields(summarize([3.0, 5.0], exact=True)), [2, 4.0, 0.0, 4.0, 4.0, True])
    np.testing.assert_equal(fields(summarize([None, nan])), [0, nan, nan, nan, nan, False])
    np.testing.assert_equal(fields(summarize([], exact=True)), [0, nan, nan, nan, nan, True])
    assert summarize([2.0]).as_dict() == {"n": 1, "mean": 2.0, "std": None, "ci95_low": None, "ci95_high": None,
                                          "exact": False, "interval": "none"}  # fmt: skip
    assert [summarize(v, exact=e).interval for v, e in (([1.0, 2.0], False), ([1.0], True), ([], False))] == [
        "t", "exact", "none"]  # fmt: skip
    assert summarize([1.0, 3.0]).format(1e3) == f"2e+03 ± {math.sqrt(2) * 1e3:.2g}"
    assert summarize([2.0], exact=True).format() == "2" and summarize([]).format() == "n/a"
    assert summarize([2.0]).format() == "2"


def cox_by_hand(xs) -> tuple[float, float]:
    """Cox's 95% interval of a log-normal mean with Student's t, from the logs (the README's formula)."""
    y = np.log(np.asarray(xs, dtype=float))
    n, m, s2 = len(y), float(np.mean(y)), float(np.var(y, ddof=1))
    half = scipy_stats.t.ppf(0.975, n - 1) * math.sqrt(s2 / n + s2**2 / (2 * (n - 1)))
    return math.exp(m + s2 / 2 - half), math.exp(m + s2 / 2 + half)


def test_a_positive_quantitys_interval_is_computed_on_the_logs_and_stays_positive():
    """The issue's ``1.2x [-2.44, 4.85]``: a ratio of three seeds whose t-interval goes below zero. On the
    logs it stays positive and holds the mean; a signed quantity keeps the t-interval."""
    values = [0.35, 1.9, 1.35]
    signed = summarize(values)
    assert signed.interval == "t" and signed.ci95_low < 0  # the t-interval of a positive quantity, below 0
    s = summarize(values, positive=True)
    assert s.interval == "log" and s.n == 3
    assert s.mean == pytest.approx(np.mean(values), rel=1e-15) and s.std == pytest.approx(np.std(values, ddof=1))
    assert (s.ci95_low, s.ci95_high) == pytest.approx(cox_by_hand(values), rel=1e-12)
    assert 0 < s.ci95_low < s.mean < s.ci95_high
    # t(0.975, 2) = 4.302653 by table: the same interval from the printed quantile
    y = np.log(values)
    half = 4.302653 * math.sqrt(np.var(y, ddof=1) / 3 + np.var(y, ddof=1) ** 2 / 4)
    assert s.ci95_high == pytest.approx(math.exp(np.mean(y) + np.var(y, ddof=1) / 2 + half), rel=1e-6)
    with_zero = summarize([0.0, 1.0, 2.0], positive=True)  # no logs: the t-interval, clipped at 0
    half = scipy_stats.t.ppf(0.975, 2) * 1.0 / math.sqrt(3)
    assert (with_zero.interval, with_zero.ci95_low, with_zero.ci95_high) == ("t", 0.0, pytest.approx(1.0 + half))
    flat = summarize([2.0, 2.0], positive=True).as_dict()  # no spread: the interval is the value itself
    assert flat == {"n": 2, "mean": 2.0, "std": 0.0, "ci95_low": 2.0, "ci95_high": 2.0, "exact": False,
                    "interval": "log"}  # fmt: skip
    assert summarize([1e-300, 1.0], positive=True).as_dict()["ci95_high"] is None  # unbounded, not an overflow


def test_on_the_logs_the_interval_covers_the_mean_where_the_exponentiated_log_t_interval_does_not():
    """The README's numbers: log-normal (sigma 0.5) samples of 16; the t-interval of the logs, exponentiated,
    is an interval of the geometric mean and covers the mean e^0.125 about 84% of the time, Cox's 95%."""
    rng = np.random.default_rng(11)
    true_mean = math.exp(0.125)
    cox = log_t = 0
    trials = 2000
    for _ in range(trials):
        x = rng.lognormal(0.0, 0.5, 16)
        s = summarize(x, positive=True, interval="t")  # the parametric interval (auto may bootstrap ~5%)
        cox += s.ci95_low <= true_mean <= s.ci95_high
        y = np.log(x)
        half = scipy_stats.t.ppf(0.975, 15) * np.std(y, ddof=1) / 4
        log_t += math.exp(np.mean(y) - half) <= true_mean <= math.exp(np.mean(y) + half)
    assert abs(cox / trials - 0.95) < 0.015  # binomial sd 0.005
    assert 0.80 < log_t / trials < 0.88


def test_auto_bootstraps_a_positive_sample_whose_logs_are_not_near_normal():
    """Shapiro-Wilk on the logs decides for a positive quantity: a log-normal sample of 32 is near-normal
    there (the log interval), a sample whose logs hold one far outlier is not (BCa, positive)."""
    lognormal = np.random.default_rng(4).lognormal(0.0, 1.0, 32)
    assert scipy_stats.shapiro(np.log(lognormal)).pvalue >= 0.05
    assert summarize(lognormal, positive=True).interval == "log"
    skewed = [1.0, 1.1, 0.9, 1.05, 0.95, 1.0, 1.02, 1e-4]
    assert scipy_stats.shapiro(np.log(skewed)).pvalue < 0.05
    s = summarize(skewed, positive=True)
    direct = scipy_stats.bootstrap((np.array(skewed),), np.mean, n_resamples=9999, method="BCa",
                                   rng=np.random.default_rng(0))  # fmt: skip
    assert s.interval == "bootstrap" and s.ci95_low > 0
    assert (s.ci95_low, s.ci95_high) == pytest.approx(tuple(direct.confidence_interval), rel=1e-12)


def test_the_95_percent_interval_covers_the_true_mean_95_percent_of_the_time():
    rng = np.random.default_rng(7)
    hits = 0
    trials = 4000
    for _ in range(trials):
        s = summarize(rng.normal(3.0, 2.0, size=8))
        hits += s.ci95_low <= 3.0 <= s.ci95_high
    assert abs(hits / trials - 0.95) < 0.012  # binomial sd 0.0034


def test_a_skewed_sample_gets_the_bca_bootstrap_interval_and_it_covers_better_than_t():
    """Lognormal(0, 1) samples of 32: Shapiro-Wilk flags them, the interval is scipy's BCa bootstrap
    (computed here independently), and over 200 samples it covers the true mean e^0.5 more often
    than the t-interval does (measured: 0.90 against 0.87 over 300)."""
    rng = np.random.default_rng(3)
    true_mean = math.exp(0.5)
    sample = rng.lognormal(0.0, 1.0, 32)
    s = summarize(sample)
    assert s.interval == "bootstrap" and scipy_stats.shapiro(sample).pvalue < 0.05
    direct = scipy_stats.bootstrap((sample,), np.mean, n_resamples=9999, method="BCa", rng=np.random.default_rng(0))
    assert (s.ci95_low, s.ci95_high) == pytest.approx(tuple(direct.confidence_interval), rel=1e-12)
    assert s.std == pytest.approx(np.std(sample, ddof=1), rel=1e-12)
    assert s.n == 32 and s.mean == pytest.approx(float(np.mean(sample)), rel=1e-14)
    boot = t = 0
    for _ in range(200):
        x = rng.lognormal(0.0, 1.0, 32)
        b, st = summarize(x), summarize(x, interval="t")
        boot += b.ci95_low <= true_mean <= b.ci95_high
        t += st.ci95_low <= true_mean <= st.ci95_high
    assert boot > t and 0.85 <= boot / 200 <= 0.97
    normal = rng.normal(3.0, 1.0, 32)
    assert scipy_stats.shapiro(normal).pvalue >= 0.05 and summarize(normal).interval == "t"
    assert summarize([1.0] * 10, interval="bootstrap").interval == "t"  # no spread: nothing to resample
    asked = summarize(normal, interval="bootstrap")  # asked for: BCa even where t would do
    direct = scipy_stats.bootstrap((normal,), np.mean, n_resamples=9999, method="BCa", rng=np.random.default_rng(0))
    assert asked.interval == "bootstrap" and asked.n == 32
    assert (asked.ci95_low, asked.ci95_high) == pytest.approx(tuple(direct.confidence_interval), rel=1e-12)


def test_gyro_noise_angle_rms_is_the_rms_of_the_integrated_noise():
    """Hand calculation on the trace: W[k] = T sum_{j<k} (v_m - v)[j], std over a window starting
    mid-block (0.7 s, blocks are 1 s), against the accumulated metric."""
    result = run(scenario("paper_fig3", duration=2.5, metrics_start=0.7))
    tr = result.trace
    noise = tr.rate_measured - tr.rate
    walk = np.concatenate([[0.0], np.cumsum(noise[:-1])]) * result.scenario.sim.period
    window = tr.time >= 0.7 - 1e-12
    assert window.sum() == 18000
    assert result.metrics["gyro_noise_angle_rms"] == pytest.approx(np.std(walk[window]), rel=1e-9)
    noise_free = run(scenario("paper_fig3_noisefree", duration=0.5, metrics_start=0.1)).metrics
    assert noise_free["gyro_noise_angle_rms"] == 0.0


def test_a_noise_free_variant_runs_once_and_its_statistics_are_exact(tmp_path):
    study = dataclasses.replace(load_study(PAPER_SEEDS), seeds=3)
    quiet = {**study.variants[0].overrides, "sensors.turret_gyro_noise": 0.0}
    noise_free = dataclasses.replace(study.variants[0], name="noise_free", overrides=quiet)
    study = dataclasses.replace(study, variants=[noise_free, study.variants[1]], reference="noise_free")
    rows = run_study(study, duration=0.3)
    assert [len(r["runs"]) for r in rows] == [1, 3]
    assert [r["runs"][0]["seed"] for r in rows] == [1, 1]
    assert rows[0]["summary"]["rate_rms"]["exact"] and rows[0]["summary"]["rate_rms"]["std"] == 0.0
    ratio = rows[1]["vs_reference"]["rate_rms"]
    ref = rows[0]["runs"][0]["metrics"]["rate_rms"]
    per_seed = [ref / r["metrics"]["rate_rms"] for r in rows[1]["runs"]]
    assert ratio["n"] == 3 and ratio["mean"] == pytest.approx(np.mean(per_seed), rel=1e-12)
    assert ratio["interval"] == "log"  # a ratio is positive: its interval on the logs
    assert (ratio["ci95_low"], ratio["ci95_high"]) == pytest.approx(cox_by_hand(per_seed), rel=1e-12)
    rms = rows[1]["summary"]["rate_rms"]  # and so is an rms
    assert rms["interval"] == "log"
    assert (rms["ci95_low"], rms["ci95_high"]) == pytest.approx(
        cox_by_hand([r["metrics"]["rate_rms"] for r in rows[1]["runs"]]), rel=1e-12
    )


@pytest.fixture(scope="module")
def paper_seeds():
    """The shipped 16-seed study cut to 8 seeds of 3 s (metrics from 0.6 s)."""
    study = load_study(PAPER_SEEDS)
    variants = [dataclasses.replace(v, overrides={**v.overrides, "metrics_start": 0.6}) for v in study.variants]
    study = dataclasses.replace(study, seeds=8, variants=variants)
    rows = {r["variant"]: r for r in run_study(study, duration=3.0)}
    return rows["feedback_alone"], rows["fig5"]


def per_seed(row, key: str) -> np.ndarray:
    *path, last = key.split(".")
    out = []
    for r in row["runs"]:
        node = r["metrics"]
        for part in path:
            node = node["observers"][part] if part in node.get("observers", {}) else node[part]
        out.append(node[last])
    return np.array(out)


def test_noisy_claims_hold_over_8_seeds(paper_seeds):
    """C4 (noisy): Fig. 5 beats feedback alone seed by seed (16 seeds of 10 s: 1.80 ± 0.03);
    C2: observer 2's estimate std is a small fraction of observer 1's (16 seeds: 0.0029 against 0.043)."""
    fb, fig5 = paper_seeds
    assert [r["seed"] for r in fb["runs"]] == list(range(1, 9)) == [r["seed"] for r in fig5["runs"]]
    ratio = per_seed(fb, "rate_rms") / per_seed(fig5, "rate_rms")
    assert fig5["vs_reference"]["rate_rms"]["mean"] == pytest.approx(np.mean(ratio), rel=1e-12)
    assert np.min(ratio) > 1.5 and np.mean(ratio) > 1.7
    std_ratio = per_seed(fb, "obs1.estimate_std") / per_seed(fb, "obs2.estimate_std")
    assert np.min(std_ratio) > 5 and np.mean(std_ratio) > 8


def test_pointing_is_the_random_walk_of_integrated_gyro_noise(paper_seeds):
    """Under feedback alone the angle is the integrated gyro noise plus the noise-free (friction-driven)
    wander: the integrator of C(s) holds the integral of v_m, so the true angle drifts as -integral of n.
    Seed by seed, angle_rms is within the noise-free angle_rms of gyro_noise_angle_rms (triangle
    inequality). With compensation and v_hat feedback the paired angle ratio stays near 1 (16 seeds of
    10 s: 0.97 [0.91, 1.02])."""
    fb, fig5 = paper_seeds
    walk = per_seed(fb, "gyro_noise_angle_rms")
    np.testing.assert_allclose(walk, per_seed(fig5, "gyro_noise_angle_rms"), rtol=1e-12)  # same noise: paired
    friction_part = run(scenario("paper_fig4_noisefree", duration=3.0, metrics_start=0.6)).metrics["angle_rms"]
    assert np.all(walk > 2 * friction_part)  # the walk dominates
    assert np.all(np.abs(per_seed(fb, "angle_rms") - walk) < friction_part)
    assert np.std(walk, ddof=1) > 0.2 * np.mean(walk)  # a wide random variable: one seed proves nothing
    angle_ratio = per_seed(fb, "angle_rms") / per_seed(fig5, "angle_rms")
    assert 0.75 < np.mean(angle_ratio) < 1.33


def test_normality_is_tested_from_8_to_5000_values_and_assumed_outside():
    """Shapiro-Wilk is defined for 3-5000 values; the product asks it only for 8 to 5000 (fewer cannot
    tell). At and just past both ends: an exponential sample of 5000 and 5001 values, and 8 and 7 values
    with one far outlier."""
    from turret_stab.stats import near_normal

    skewed = list(np.random.default_rng(5).exponential(1.0, 5001))
    assert scipy_stats.shapiro(skewed[:5000]).pvalue < 1e-6
    assert not near_normal(skewed[:5000]) and near_normal(skewed)
    outlier = [0.0, 0.1, 0.2, 0.0, 0.1, 0.2, 0.1, 10.0]  # one far outlier
    assert scipy_stats.shapiro(outlier).pvalue < 1e-3
    assert not near_normal(outlier) and near_normal(outlier[1:])
