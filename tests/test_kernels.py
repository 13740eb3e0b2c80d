"""The kernels as pure functions, at the boundaries a loop run rarely hits exactly (zero rates, the
torque limits), against values written out by hand."""

from __future__ import annotations

import functools
import math
import operator

import pytest

from turret_stab import kernels
from turret_stab.kernels import SIGN_COMMAND, SIGN_MEASURED, SIGN_SMOOTH, compensation_sign, compensation_torque


@pytest.mark.parametrize(
    ("mode", "v_rm", "v_dm", "expected"),
    [
        (SIGN_MEASURED, 0.0, 5.0, 0.0), (SIGN_MEASURED, 1e-300, 0.0, 1.0), (SIGN_MEASURED, -1e-300, 0.0, -1.0),
        (SIGN_COMMAND, 5.0, 0.0, 0.0), (SIGN_COMMAND, 0.0, 1e-300, -1.0), (SIGN_COMMAND, 0.0, -1e-300, 1.0),
        (SIGN_SMOOTH, 0.0, 1.0, 0.0), (SIGN_SMOOTH, 1e-3, 0.0, math.tanh(0.5)),
        (SIGN_SMOOTH, -4e-3, 0.0, math.tanh(-2.0)),
    ],
)  # fmt: skip
def test_the_sign_sources_at_zero_and_either_side(mode, v_rm, v_dm, expected):
    """s(0) = 0 for the measured and the commanded sign (the commanded relative rate is -v_d)."""
    assert compensation_sign(mode, v_rm, 2e-3, v_dm) == expected


def test_the_compensation_is_signed_only_for_a_coulomb_level():
    assert compensation_torque(0.05, -1.0, True) == -0.05
    assert compensation_torque(0.05, 0.0, True) == 0.0
    assert compensation_torque(-0.03, 1.0, False) == -0.03 == compensation_torque(-0.03, -1.0, False)


def test_paper_friction_is_zero_at_rest_and_eq22_either_side():
    assert kernels.paper_friction(0.05, 0.01, 0.01, 138.0, 0.0) == 0.0
    v = 2e-3
    eq22 = 0.05 + 0.01 * v + 0.01 * math.exp(-138.0 * v)
    assert kernels.paper_friction(0.05, 0.01, 0.01, 138.0, v) == eq22
    assert kernels.paper_friction(0.05, 0.01, 0.01, 138.0, -v) == -eq22


def test_the_difference_equation_clamps_at_the_limits_and_updates_with_the_applied_output():
    """Order 1, b = [2, 1], a = [1, -0.5], w = [1, -0.2]: y = 2 e + z; z' = 1 e + 0.5 y inside the limits,
    z' = 1 e + 0.5 y_a - 0.2 (y_a - y) while clamped."""
    c, z = [2.0, 1.0, 1.0, -0.5, 1.0, -0.2], [0.25]
    assert kernels.tdf2_update(c, 0, 2, z, 0, 1, 1.0, -1.0, 1.0) == 1.0  # 2.25 clamped to the high limit
    assert z == [pytest.approx(1.0 + 0.5 * 1.0 - 0.2 * (1.0 - 2.25), rel=1e-15)]
    assert kernels.tdf2_update(c, 0, 2, z, 0, 1, -2.0, -1.0, 1.0) == -1.0  # -2.25 clamped to the low limit
    assert z == [pytest.approx(-2.0 + 0.5 * -1.0 - 0.2 * (-1.0 + 2.25), rel=1e-15)]
    assert kernels.tdf2_update(c, 0, 2, z, 0, 1, 1.5, -1.0, 1.0) == 0.25  # inside: not clamped
    assert z == [pytest.approx(1.5 + 0.5 * 0.25, rel=1e-15)]
    assert kernels.tdf2_update([3.0], 0, 1, [], 0, 0, 2.0, -math.inf, math.inf) == 6.0  # order 0: a gain


def test_observer_update_dispatches_each_kind_to_its_own_update():
    """The compiled backend's dispatch (the Python backend calls OBSERVER_UPDATES directly)."""
    p = {0: [20.0, 1e-3, 2.0], 1: [90.0, 1800.0, 1e-3, 2.0], 2: [20.0, 1.5, 1e-3, 2.0],
         3: [1e-3, 2.0, 1.0, 0.1, 0.1, 1.0, -0.8], 4: [400.0, 4e4, 1e-3, 2.0]}  # fmt: skip
    x0 = {0: [0.01, math.nan, 0.2, 1.0, 1.0], 1: [0.01, 0.1, 0.2, 1.0], 2: [0.01, math.nan, 0.3, 0.2, 1.0],
          3: [0.0, math.nan, 0.2, 1.0, 0.05], 4: [0.0, 0.1, 0.02, 0.2]}  # fmt: skip
    for kind, update in enumerate(kernels.OBSERVER_UPDATES):
        direct, dispatched = list(x0[kind]), list(x0[kind])
        update(p[kind], direct, 0.3, 0.25, -1.0)
        kernels.observer_update(kind, p[kind], dispatched, 0.3, 0.25, -1.0)
        assert repr(dispatched) == repr(direct) != repr(x0[kind]), kind


# --- the metrics' reductions: numpy's arithmetic, to the bit ----------------------------------------------

_LENGTHS = [*range(1, 140), 255, 256, 257, 1000, 8191, 8192, 8193, 10_000, 10_001, 20_003]


def _columns(rng, n: int) -> list:
    import numpy as np

    wide = rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 4, n)  # magnitudes apart: the order of the sums shows
    zeros = np.where(rng.random(n) < 0.5, 0.0, -0.0)
    zeros[rng.integers(n)] = rng.standard_normal() if n > 3 else zeros[0]
    return [wide, rng.uniform(-1, 1) + 1e-9 * rng.standard_normal(n), zeros, -np.abs(zeros)]


def test_the_plain_reductions_are_numpys_to_the_bit_at_every_length_around_its_block_sizes():
    """kernels.pairwise_sum / _squares / _products (plain Python) against np.sum and np.mean: numpy's pairwise
    summation (8 running sums up to 128 values, halves above) has other last bits than a sum in order, so a
    kernel that summed otherwise would differ on these magnitudes."""
    import numpy as np

    rng = np.random.default_rng(26)
    in_order_differs = []
    for n in [n for n in _LENGTHS if n <= 1000]:
        x, y = _columns(rng, n)[:2]
        in_order_differs.append(functools.reduce(operator.add, x.tolist(), 0.0) != float(np.sum(x)))
        mx, my = float(np.mean(x)), float(np.mean(y))
        assert kernels.pairwise_sum(x, 0, n, n) == float(np.sum(x)), n  # (one chunk: n < numpy's buffer)
        assert kernels.pairwise_squares(x, mx, 0, n, n) == float(np.sum(np.square(x - mx))), n
        assert kernels.pairwise_products(x, mx, y, my, 0, n, n) == float(np.sum((x - mx) * (y - my))), n
    assert sum(in_order_differs) > len(in_order_differs) / 2  # (the data tell the orders of summation apart)


def test_the_compiled_block_moments_are_the_numpy_ones_to_the_bit():
    """turret_stab.compiled.block_moments (what the metrics use when the compiled backend is loaded) against the
    metrics' numpy path, at lengths around numpy's block sizes, on signed zeros, NaN and infinities."""
    np = pytest.importorskip("numpy")
    pytest.importorskip("numba")
    from turret_stab.jitcache import load
    from turret_stab.metrics import _add_all, _Moments, numpy_chunk

    compiled = load()[0]
    chunk = numpy_chunk(compiled, np.getbufsize())
    old_numpy = tuple(int(part) for part in np.__version__.split(".")[:2]) < (2, 3)
    assert chunk == np.getbufsize() if old_numpy else chunk > np.getbufsize()  # (numpy 2.3 stopped chunking)
    rng = np.random.default_rng(8608)
    specials = [np.array([0.0, -0.0, 1.0]), np.array([-0.0, 0.0, -1.0]), np.array([-0.0] * 20),
                np.array([1.0, np.nan, -1.0] * 5), np.array([np.inf, -np.inf, 2.0]),
                np.array([1.0, np.inf])]  # fmt: skip
    cases = [c for n in _LENGTHS for c in _columns(rng, n)] + specials

    def numpy_moments(x):  # the block's moments as the metrics' numpy path computes them
        mean = np.mean(x)
        return mean, np.sum(np.square(x - mean)), np.min(x) + 0.0, np.max(x) + 0.0

    def merged(x, kernel: bool):  # the metrics' moments after the block, either path
        moments = _Moments()
        with pytest.MonkeyPatch.context() as mp:
            if not kernel:
                mp.setattr("turret_stab.metrics._reductions", lambda: None)
            _add_all([(moments, x)])
        return moments.n, moments.mean, moments.m2, moments.minimum, moments.maximum

    for column in cases:
        with np.errstate(invalid="ignore"):  # (inf - inf)
            want = numpy_moments(column)
            got = compiled.block_moments(column, chunk)
            assert np.array_equal(got, want, equal_nan=True), (len(column), got, want)
            assert np.signbit(got).tolist() == np.signbit(want).tolist(), (len(column), got, want)
            assert np.array_equal(merged(column, True), merged(column, False), equal_nan=True), len(column)
            y = cases[0][: len(column)] if len(cases[0]) >= len(column) else column
            mx, my = float(np.mean(column)), float(np.mean(y))
            products = compiled.pairwise_products(column, mx, y, my, 0, len(column), chunk)
            assert np.array_equal(products, np.sum((column - mx) * (y - my)), equal_nan=True), len(column)
    for column in cases[:300]:  # the plain kernel is the compiled one's source
        n = len(column)
        assert np.array_equal(kernels.block_moments(column, chunk), compiled.block_moments(column, chunk),
                              equal_nan=True), n  # fmt: skip


def test_a_runs_metrics_are_the_same_numbers_with_the_compiled_reductions_and_without():
    """The metrics of a two-axis run (every section: axes, line of sight with its fitted lines, hull) from its
    blocks, once with the compiled backend loaded (its reductions) and once through numpy: equal to the bit."""
    pytest.importorskip("numba")
    import copy

    from turret_stab import load_scenario
    from turret_stab.loop import ClosedLoop

    # three blocks of 1 s, the window from the middle of the first
    scenario = load_scenario("two_axis_terrain", {"sim.backend": "compiled", "metrics_start": 0.5}, duration=2.5)
    loop = ClosedLoop(scenario)
    blocks = []
    loop.run(sinks=[lambda block, start: blocks.append((copy.deepcopy(block), start))])

    with_kernels = _metrics(scenario, blocks, kernel=True)
    assert len(blocks) == 3
    assert with_kernels["los"]["traverse_drift_mrad_s"] is not None and with_kernels["axes"]
    assert with_kernels == _metrics(scenario, blocks, kernel=False)


def _metrics(scenario, blocks, kernel: bool) -> dict:
    """The run's metrics from its ``blocks`` [(block, start)], with the compiled reductions or through numpy."""
    from turret_stab.metrics import MetricsAccumulator

    acc = MetricsAccumulator(scenario)
    with pytest.MonkeyPatch.context() as mp:
        if not kernel:
            mp.setattr("turret_stab.metrics._reductions", lambda: None)
        for block, start in blocks:
            acc.add(block, start)
    return acc.result()


def test_read_only_columns_give_the_same_metrics_and_no_type_error_with_the_compiled_reductions():
    """A user's ``MetricsAccumulator.add`` of blocks whose columns are read-only (a frozen trace, a read-only
    memmap, np.broadcast_to): the compiled reductions' signatures take writeable arrays only, so with the compiled
    backend loaded such columns go through numpy, the same numbers (they raised TypeError "No matching
    definition"). A two-axis run: the axes', line of sight's (its fitted lines) and hull's reductions."""
    pytest.importorskip("numba")
    import copy

    import numpy as np

    from turret_stab import load_scenario
    from turret_stab.jitcache import load
    from turret_stab.loop import ClosedLoop

    load()
    scenario = load_scenario("two_axis_terrain", {"sim.backend": "compiled", "metrics_start": 0.1}, duration=0.3)
    blocks = []
    ClosedLoop(scenario).run(sinks=[lambda block, start: blocks.append((copy.deepcopy(block), start))])
    frozen = copy.deepcopy(blocks)
    for block, _ in frozen:
        for _, column in block.columns():
            column.flags.writeable = False

    want = _metrics(scenario, blocks, kernel=False)
    assert want["los"]["traverse_drift_mrad_s"] is not None
    assert _metrics(scenario, frozen, kernel=True) == want == _metrics(scenario, blocks, kernel=True)
    assert not np.shares_memory(frozen[0][0].time, blocks[0][0].time)


def test_compiled_reductions_that_numpy_does_not_agree_with_are_not_used():
    """The metrics use the compiled reductions only after a probe finds numpy's numbers with them: a numpy whose
    sums come out otherwise (here its numpy path perturbed) keeps the metrics on numpy."""
    pytest.importorskip("numba")
    from turret_stab import metrics
    from turret_stab.jitcache import load

    load()
    assert metrics._reductions() is not None
    real = metrics.numpy_moments
    with pytest.MonkeyPatch.context() as mp:
        perturbed = lambda columns: [(math.nextafter(m, math.inf), *rest) for m, *rest in real(columns)]  # noqa: E731
        mp.setattr(metrics, "numpy_moments", perturbed)
        metrics.numpy_chunk.cache_clear()
        assert metrics._reductions() is None
    metrics.numpy_chunk.cache_clear()
    assert metrics._reductions() is not None


def test_a_block_longer_than_the_probe_gives_numpys_moments_with_the_compiled_reductions():
    """metrics.numpy_chunk's probe is three buffers long (24,589 values); a run's block is up to MAX_BLOCK_STEPS
    samples (100,000 at a 1e-5 s period). A numpy that reduces at once (2.3 and later) must not have its blocks
    cut into probe-long chunks: the compiled moments and line of 30,000 and 100,000 values are numpy's, to the bit."""
    np = pytest.importorskip("numpy")
    pytest.importorskip("numba")
    from turret_stab import metrics
    from turret_stab.jitcache import load
    from turret_stab.loop import MAX_BLOCK_STEPS

    compiled = load()[0]
    chunk = metrics.numpy_chunk(compiled, np.getbufsize())
    rng = np.random.default_rng(3)
    for n in (3 * np.getbufsize() + 14, 30_000, MAX_BLOCK_STEPS):
        x = rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 4, n)
        t = np.arange(n) * 1e-5
        want = (metrics.numpy_moments([x, t]), metrics._numpy_line(t, x))
        assert ([compiled.block_moments(c, chunk) for c in (x, t)], metrics._compiled_line(compiled, chunk, t, x)) \
            == want, n  # fmt: skip


def test_unaligned_columns_give_the_same_metrics_with_the_compiled_reductions_and_without():
    """numpy reduces an unaligned array in chunks of its buffer, so the metrics send such columns (a user's, from
    a byte buffer) through numpy: the same numbers either way, 30,000 samples (over three buffers)."""
    pytest.importorskip("numba")
    import numpy as np

    from turret_stab import metrics
    from turret_stab.jitcache import load

    load()
    n = 30_000
    rng = np.random.default_rng(11)
    t = np.frombuffer(bytearray(8 * n + 1), dtype=np.float64, count=n, offset=1)
    x = np.frombuffer(bytearray(8 * n + 1), dtype=np.float64, count=n, offset=1)
    t[:], x[:] = np.arange(n) * 1e-4, rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 4, n)
    assert not t.flags.aligned and t.flags.writeable

    def line(kernel: bool) -> tuple:
        fitted = metrics._Line()
        with pytest.MonkeyPatch.context() as mp:
            if not kernel:
                mp.setattr(metrics, "_reductions", lambda: None)
            fitted.add(t, x)
        return fitted.mean_t, fitted.mean_x, fitted.mtt, fitted.mtx, fitted.x.mean, fitted.x.m2

    assert line(True) == line(False)
