"""The per-step equations, written once for both backends.

Every function here is plain Python on floats and on preallocated indexable state (a ``list`` on the
Python backend, a ``float64`` array row on the compiled backend), with no allocation, no attribute
access and no exceptions, so that numba's ``njit`` compiles the same source
(:mod:`turret_stab.compiled`) that the Python components call (:mod:`turret_stab.friction`,
:mod:`turret_stab.controller`, :mod:`turret_stab.observers`). The arithmetic is IEEE double in the
same order on both, so the two backends agree to the last bit.

State and parameter layouts (``x`` is mutated in place; ``p`` is read only):

* observers: ``x[0]`` is ``f_hat`` (N m) and ``x[1]`` is ``v_hat`` (rad/s, NaN if none); the rest
  is the observer's own memory. ``p`` ends with the control period T (s) and the axis inertia J
  (kg m^2) where the observer needs them.
* the transposed direct form II (:func:`tdf2_update`): coefficients ``b`` and ``a`` (``a[0] = 1``)
  at offsets into ``p``, state ``z`` (n = order values) at an offset into ``x``.
"""

from __future__ import annotations

from math import exp, expm1, inf, nan, tanh

SIGN_MEASURED, SIGN_SMOOTH, SIGN_COMMAND = 0, 1, 2
"""Sign sources of the compensation and the observers (``[compensation] sign``)."""


def sign(x: float) -> float:
    """Signum s(x) of the paper: +1, -1, or 0 at exactly 0."""
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def paper_friction(coulomb: float, viscous: float, stribeck: float, decay: float, v: float) -> float:
    """Eq. (2)/(22) in N m: ``(coulomb + viscous |v| + stribeck exp(-decay |v|)) s(v)`` at relative rate v (rad/s)."""
    if v > 0.0:
        return coulomb + viscous * v + stribeck * exp(-decay * v)
    if v < 0.0:
        return -(coulomb - viscous * v + stribeck * exp(decay * v))
    return 0.0


def lugre_friction(p, x, v: float, time: float) -> float:
    """LuGre friction in N m at relative rate v (rad/s) and callback time ``time`` (s).

    ``p = [sigma0, sigma1, sigma2, coulomb, stribeck, stribeck_velocity]``;
    ``x = [z, started, last_time]``. See :class:`turret_stab.friction.LuGreFriction`.
    """
    sigma0, sigma1, sigma2, fc, fs, vs = p[0], p[1], p[2], p[3], p[4], p[5]
    speed = abs(v)
    g = fc + fs * exp(-speed / vs)
    if x[1] == 0.0:  # steady sliding at the initial rate: dz/dt = 0
        x[0] = (g if v > 0.0 else (-g if v < 0.0 else 0.0)) / sigma0
        x[1] = 1.0
        x[2] = time
    elif time != x[2]:  # advance z over [last_time, time] with the current v
        if speed > 0.0:
            z_ss = g / sigma0 if v > 0.0 else -g / sigma0
            x[0] = z_ss + (x[0] - z_ss) * (1.0 + expm1(-sigma0 * speed / g * (time - x[2])))
        x[2] = time
    z = x[0]
    z_dot = v - sigma0 * speed * z / g
    return sigma0 * z + sigma1 * z_dot + sigma2 * v


def tdf2_update(c, b0: int, a0: int, x, z0: int, n: int, e: float, low: float, high: float) -> float:
    """One sample of the transposed direct form II of order ``n``, the output clamped to [low, high].

    Coefficients ``b = c[b0 : b0 + n + 1]``, ``a = c[a0 : a0 + n + 1]`` (``a[0] = 1``) and, read only while
    the output is clamped, the anti-windup polynomial ``w = c[a0 + n + 1 : a0 + 2 n + 2]`` (``w[0] = 1``);
    state ``z = x[z0 : z0 + n]`` (offsets, not slices: a list's slice is a copy)::

        y = b[0] e + z[0],  y_a = clamp(y),
        z[i] = z[i+1] + b[i+1] e - a[i+1] y_a + w[i+1] (y_a - y)      (z[n] = 0)

    which is ``w y = b e + (w - a) y_a``: ``a y = b e`` while ``y_a = y``, and the poles of ``w`` while
    clamped. Returns ``y_a``. See :class:`turret_stab.controller.DiscreteController`.
    """
    y = c[b0] * e + (x[z0] if n > 0 else 0.0)
    y_a = low if y < low else (high if y > high else y)
    w0 = a0 + n + 1
    if y_a == y:
        for i in range(n - 1):
            x[z0 + i] = x[z0 + i + 1] + c[b0 + i + 1] * e - c[a0 + i + 1] * y
        if n > 0:
            x[z0 + n - 1] = 0.0 + c[b0 + n] * e - c[a0 + n] * y
    else:
        for i in range(n - 1):
            x[z0 + i] = x[z0 + i + 1] + c[b0 + i + 1] * e - c[a0 + i + 1] * y_a + c[w0 + i + 1] * (y_a - y)
        if n > 0:
            x[z0 + n - 1] = 0.0 + c[b0 + n] * e - c[a0 + n] * y_a + c[w0 + n] * (y_a - y)
    return y_a


def shaft_torque(twist: float, twist_rate: float, stiffness: float, damping: float, half_play: float) -> float:
    """A compliant drive's shaft torque in N m (+ on the load, - on the rotor): spring and damper on the twist
    q_rotor - q_load (rad) beyond the free play +-``half_play``, nothing inside it."""
    if twist > half_play:
        return stiffness * (twist - half_play) + damping * twist_rate
    if twist < -half_play:
        return stiffness * (twist + half_play) + damping * twist_rate
    return 0.0


def compensation_sign(mode: int, v_rm: float, width: float, v_dm: float) -> float:
    """s(v_r) for the compensation and observers: the measured relative rate's sign, ``tanh(v_rm / width)``,
    or the sign of the commanded relative rate ``-v_dm`` (``mode``: one of ``SIGN_*``)."""
    if mode == SIGN_MEASURED:
        return 1.0 if v_rm > 0.0 else (-1.0 if v_rm < 0.0 else 0.0)
    if mode == SIGN_SMOOTH:
        return tanh(v_rm / width)
    return -1.0 if v_dm > 0.0 else (1.0 if v_dm < 0.0 else 0.0)


def compensation_torque(f_hat: float, s: float, signed: bool) -> float:
    """Eq. (19)'s compensation in N m: ``f_hat s(v_r)`` for a Coulomb level, ``f_hat`` for a disturbance estimate."""
    return f_hat * s if signed else f_hat


def reduced_order_update(p, x, u_prev: float, v_meas: float, s: float) -> None:
    """Theorem 1, Eq. (6), forward Euler. ``p = [k, T, J]``; ``x = [f_hat, v_hat, v_prev, sign_prev, started]``."""
    if x[4] != 0.0:
        accel = p[2] * ((v_meas - x[2]) / p[1])
        k = p[0]
        x[0] += p[1] * (-k * x[0] + k * x[3] * (u_prev - accel))
    x[4] = 1.0
    x[2] = v_meas
    x[3] = s


def state_update(p, x, u_prev: float, v_meas: float, s: float) -> None:
    """Theorem 2, Eqs. (10)-(11), forward Euler. ``p = [k1, k2, T, J]``; ``x = [f_hat, v_hat, v_prev, sign_prev]``."""
    s_prev = x[3]
    rate_error = x[2] - x[1]
    v_hat_dot = (u_prev - x[0] * s_prev) / p[3] + p[0] * rate_error
    f_hat_dot = -(p[1] * p[3]) * s_prev * rate_error
    x[1] += p[2] * v_hat_dot
    x[0] += p[2] * f_hat_dot
    x[2] = v_meas
    x[3] = s


def friedland_park_update(p, x, u_prev: float, v_meas: float, s: float) -> None:
    """Friedland-Park on the absolute rate, forward Euler.

    ``p = [k, mu, T, J]``; ``x = [f_hat, v_hat, z, v_prev, started]``.
    """
    k, mu = p[0], p[1]
    if x[4] != 0.0:
        v = x[3]
        sv = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
        slope = k * mu * abs(v) ** (mu - 1.0) if v != 0.0 or mu >= 1.0 else 0.0
        x[2] += p[2] * slope * ((u_prev - x[0] * sv) / p[3]) * sv
    else:
        x[2] = x[0] + k * abs(v_meas) ** mu
        x[4] = 1.0
    x[0] = x[2] - k * abs(v_meas) ** mu
    x[3] = v_meas


def dob_update(p, x, u_prev: float, v_meas: float, s: float) -> None:
    """Disturbance observer: Tustin Q on ``u[k-1] - J (v_m[k] - v_m[k-1]) / T``.

    ``p = [T, J, n, b_0..b_n, a_0..a_n]``; ``x = [f_hat, v_hat, v_prev, started, z_0..z_{n-1}]``.
    """
    n = int(p[2])
    residual = u_prev - p[1] * ((v_meas - x[2]) / p[0]) if x[3] != 0.0 else 0.0
    x[3] = 1.0
    x[2] = v_meas
    x[0] = tdf2_update(p, 3, 4 + n, x, 4, n, residual, -inf, inf)


def eso_update(p, x, u_prev: float, v_meas: float, s: float) -> None:
    """Linear ESO, forward Euler. ``p = [beta1, beta2, T, J]``; ``x = [f_hat, v_hat, z2, v_prev]``."""
    error = x[3] - x[1]
    z1_dot = x[2] + u_prev / p[3] + p[0] * error
    x[2] += p[2] * p[1] * error
    x[1] += p[2] * z1_dot
    x[0] = -p[3] * x[2]
    x[3] = v_meas


OBSERVER_UPDATES = (reduced_order_update, state_update, friedland_park_update, dob_update, eso_update)
"""The built-in observers' updates, indexed by their ``kernel`` code."""


def observer_update(kind: int, p, x, u_prev: float, v_meas: float, s: float) -> None:
    """Dispatch to the update of built-in observer ``kind`` (an index into :data:`OBSERVER_UPDATES`)."""
    if kind == 0:
        reduced_order_update(p, x, u_prev, v_meas, s)
    elif kind == 1:
        state_update(p, x, u_prev, v_meas, s)
    elif kind == 2:
        friedland_park_update(p, x, u_prev, v_meas, s)
    elif kind == 3:
        dob_update(p, x, u_prev, v_meas, s)
    else:
        eso_update(p, x, u_prev, v_meas, s)


def road_forces(
    times, speed, station_x, station_side, grid, heights, slopes, integrals, contact, spring, damper, preload, out
):  # fmt: skip
    """Per block, not per step: the road's force on every station at ``times`` (s), written to ``out``
    (row-major, a row per time, N): ``spring (u + preload) + damper du/dt`` with u the road under the station
    (m; the moving average over ``contact`` m if it is > 0) and du/dt its rate (m/s), from the profile
    ``heights[side]`` on ``grid`` (m, ascending) with segment ``slopes`` and running ``integrals``
    (:class:`turret_stab.vehicle.RoadInput`, whose ``at`` is this arithmetic vectorized, to the bit). A point's
    segment is the last grid point at or before it (the first and last segments extended), followed from step to
    step (each station moves a fraction of a segment a step)."""
    width = len(station_x)
    last = len(grid) - 2
    half = 0.5 * contact
    for j in range(width):
        side = station_side[j]
        qa = qb = -1
        for i in range(len(times)):
            s = speed * times[i] + station_x[j]
            if contact > 0.0:
                a = s + half
                qa = _segment(grid, last, a, qa)
                tau = a - grid[qa]
                h, slope = heights[side, qa], slopes[side, qa]
                u_a, i_a = h + tau * slope, integrals[side, qa] + tau * (h + 0.5 * tau * slope)
                b = s - half
                qb = _segment(grid, last, b, qb)
                tau = b - grid[qb]
                h, slope = heights[side, qb], slopes[side, qb]
                u_b, i_b = h + tau * slope, integrals[side, qb] + tau * (h + 0.5 * tau * slope)
                u = (i_a - i_b) / contact
                du = speed * (u_a - u_b) / contact
            else:
                qa = _segment(grid, last, s, qa)
                slope = slopes[side, qa]
                u = heights[side, qa] + (s - grid[qa]) * slope
                du = speed * slope
            out[i * width + j] = spring * (u + preload[j]) + damper * du


def _segment(grid, last, x, q):
    """The segment of ``x`` on ``grid``: the last q in [0, last] with grid[q] <= x (0 before the grid), searched
    from ``q`` (a previous point's; -1: none), as ``np.searchsorted(grid, x, "right") - 1`` clipped."""
    if q < 0:
        low, high = 0, last + 1  # bisect: grid[low] <= x < grid[high] where they exist
        if x < grid[0]:
            return 0
        while high - low > 1:
            middle = (low + high) // 2
            if grid[middle] <= x:
                low = middle
            else:
                high = middle
        return low
    while q < last and grid[q + 1] <= x:
        q += 1
    while q > 0 and grid[q] > x:
        q -= 1
    return q


# Per block, not per step: the metrics' reductions (turret_stab.metrics), as numpy computes them, to the bit.


def pairwise_sum(x, lo, n, chunk):
    """``x[lo:lo + n]``'s sum as ``np.add.reduce`` adds a contiguous float64 array, to the bit: numpy's pairwise
    summation (``pairwise_sum`` in numpy/_core/src/umath/loops_utils.h.src: under 8 values one by one, up to 128 in
    8 running sums, above that the two halves, the first a multiple of 8 long) of each ``chunk`` values, added one
    after the other to the identity 0 (numpy < 2.3 reduces in chunks of its buffer size, 8192; later ones at once:
    :func:`turret_stab.metrics.numpy_chunk` asks numpy which)."""
    return _chunked(x, lo, n, 0.0, x, 0.0, False, chunk)


def pairwise_squares(x, mean, lo, n, chunk):
    """``np.sum(np.square(x[lo:lo + n] - mean))``, to the bit (:func:`pairwise_sum` of the squares)."""
    return _chunked(x, lo, n, mean, x, mean, True, chunk)


def pairwise_products(x, mean_x, y, mean_y, lo, n, chunk):
    """``np.sum((x - mean_x) * (y - mean_y))`` over ``[lo, lo + n)``, to the bit."""
    return _chunked(x, lo, n, mean_x, y, mean_y, True, chunk)


def _chunked(x, lo, n, mean_x, y, mean_y, centred, chunk):
    total = 0.0
    end = lo + n
    while lo < end:
        size = min(chunk, end - lo)
        total += _pairwise(x, lo, size, mean_x, y, mean_y, centred)
        lo += size
    return total


def _pairwise(x, lo, n, mean_x, y, mean_y, centred):
    """numpy's pairwise sum of ``x[i]`` or, ``centred``, of ``(x[i] - mean_x) (y[i] - mean_y)`` over ``[lo, lo + n)``
    (one loop each: a test inside the loop kept numba from vectorizing it)."""
    if n > 128:
        half = n // 2
        half -= half % 8
        return _pairwise(x, lo, half, mean_x, y, mean_y, centred) + _pairwise(
            x, lo + half, n - half, mean_x, y, mean_y, centred
        )
    end = lo + n
    if n < 8:
        res = 0.0
        for i in range(lo, end):
            res += (x[i] - mean_x) * (y[i] - mean_y) if centred else x[i]
        return res
    stop = end - n % 8
    if centred:
        r = _products8(x, lo, mean_x, y, mean_y)
        for i in range(lo + 8, stop, 8):
            r = _add8(r, _products8(x, i, mean_x, y, mean_y))
    else:
        r = _values8(x, lo)
        for i in range(lo + 8, stop, 8):
            r = _add8(r, _values8(x, i))
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    for i in range(stop, end):
        res += (x[i] - mean_x) * (y[i] - mean_y) if centred else x[i]
    return res


def _values8(x, i):
    return x[i], x[i + 1], x[i + 2], x[i + 3], x[i + 4], x[i + 5], x[i + 6], x[i + 7]


def _products8(x, i, mx, y, my):
    return ((x[i] - mx) * (y[i] - my), (x[i + 1] - mx) * (y[i + 1] - my), (x[i + 2] - mx) * (y[i + 2] - my),
            (x[i + 3] - mx) * (y[i + 3] - my), (x[i + 4] - mx) * (y[i + 4] - my), (x[i + 5] - mx) * (y[i + 5] - my),
            (x[i + 6] - mx) * (y[i + 6] - my), (x[i + 7] - mx) * (y[i + 7] - my))  # fmt: skip


def _add8(r, v):
    return r[0] + v[0], r[1] + v[1], r[2] + v[2], r[3] + v[3], r[4] + v[4], r[5] + v[5], r[6] + v[6], r[7] + v[7]


def _extremes(x):
    """(min, max) of ``x`` (no NaN), in 4 running pairs (the loop vectorizes; which zero wins may differ)."""
    l0 = l1 = l2 = l3 = h0 = h1 = h2 = h3 = x[0]
    stop = len(x) - len(x) % 4
    for i in range(0, stop, 4):
        a, b, c, d = x[i], x[i + 1], x[i + 2], x[i + 3]
        l0, l1, l2, l3 = (a if a < l0 else l0), (b if b < l1 else l1), (c if c < l2 else l2), (d if d < l3 else l3)
        h0, h1, h2, h3 = (a if a > h0 else h0), (b if b > h1 else h1), (c if c > h2 else h2), (d if d > h3 else h3)
    for i in range(stop, len(x)):
        v = x[i]
        l0, h0 = (v if v < l0 else l0), (v if v > h0 else h0)
    return min(min(l0, l1), min(l2, l3)), max(max(h0, h1), max(h2, h3))


def _has_nan(x):
    for i in range(len(x)):  # noqa: SIM110 (numba compiles no generator into a loop)
        if x[i] != x[i]:
            return True
    return False


def block_moments(x, chunk):
    """(mean, M2 = sum of squared deviations, min, max) of the block ``x`` (n > 0 values), as the metrics' numpy
    path computes them (:func:`turret_stab.metrics.numpy_moments`), to the bit: numpy's mean and sum of squares
    (:func:`pairwise_sum`), NaN for min and max if any value is NaN, and a zero min or max as +0."""
    n = len(x)
    mean = pairwise_sum(x, 0, n, chunk) / n
    m2 = pairwise_squares(x, mean, 0, n, chunk)
    low, high = _extremes(x)
    if mean != mean and _has_nan(x):  # (a NaN makes the sum NaN)
        return mean, m2, nan, nan
    return mean, m2, low + 0.0, high + 0.0
