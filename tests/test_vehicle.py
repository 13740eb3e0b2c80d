"""The two-axis vehicle: suspension modes, ISO 8608 roads, hull response, kinematic leaks, unbalance,
and the paper's one-axis results unchanged by the per-axis loop."""

from __future__ import annotations

import functools
import itertools
import json
import math
from typing import Any

import mujoco
import numpy as np
import pytest
from conftest import ROOT, SCENARIOS
from scipy import signal

from turret_stab import ScenarioError, load_scenario, road, run
from turret_stab.loop import ClosedLoop
from turret_stab.model import installed_callbacks
from turret_stab.scenario import load_model, scenario_from_text
from turret_stab.vehicle import RoadInput, VehicleSpec, pitch_frequency

TWO_AXIS = """
name = "vehicle-test"
duration = {duration}
metrics_start = {start}
seed = {seed}
[sim]
model = "turret_two_axis"
"""


def two_axis(hull: str, duration: float = 2.0, start: float = 0.0, seed: int = 1, extra: str = ""):
    text = TWO_AXIS.format(duration=duration, start=start, seed=seed) + "[hull]\n" + hull + "\n" + extra
    return scenario_from_text(text, "vehicle-test.toml")


def effective_mass(tm) -> np.ndarray:
    """Bounce, pitch, roll block of M with the (free, frictionless) azimuth and elevation joints eliminated."""
    m = tm.mass_matrix()
    v = list(tm.vehicle_dofs)
    f = [tm.axis("azimuth").dof, tm.axis("elevation").dof]
    return m[np.ix_(v, v)] - m[np.ix_(v, f)] @ np.linalg.solve(m[np.ix_(f, f)], m[np.ix_(f, v)])


def suspension_matrices(vehicle: VehicleSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    jac = np.array([[1.0, -x, y] for _, x, y in vehicle.stations()])
    return jac, vehicle.spring * jac.T @ jac, vehicle.damper * jac.T @ jac


# --- the road ------------------------------------------------------------------------------


def test_iso_8608_class_means_are_16e_6_times_4_to_the_class():
    assert [road.class_psd(c) for c in "ABCDEFGH"] == pytest.approx([16e-6 * 4**i for i in range(8)], rel=1e-15)
    assert road.psd(np.array([0.1, 0.2, 1.0]), "E") == pytest.approx([4096e-6, 1024e-6, 40.96e-6], rel=1e-12)
    # the closed-form band rms against the numerical integral of the PSD (NOTES: D 14.2 mm, E 28.4 mm)
    n = np.geomspace(0.05, 3.0, 200_001)
    assert road.band_rms("D", (0.05, 3.0)) == pytest.approx(math.sqrt(np.trapezoid(road.psd(n, "D"), n)), rel=1e-6)
    assert road.band_rms("E", (0.05, 3.0)) == pytest.approx(0.02838, rel=1e-3)
    for waviness in (1.0, 1.5, 2.5, 3.0):  # ISO 8608's w = 2 is the default; 1 takes the log branch
        integrand = 16e-6 * 4**3 * (n / 0.1) ** -waviness  # class D
        expected = math.sqrt(np.trapezoid(integrand, n))
        assert road.band_rms("D", (0.05, 3.0), waviness) == pytest.approx(expected, rel=1e-6), waviness


@pytest.mark.parametrize("road_class", ["C", "E", "G"])
def test_the_generated_road_has_the_class_psd_over_the_band(road_class):
    """Eight roads of 10 km (a Gaussian road's variance over one 3 km stretch varies by 5%): Welch's PSD averaged
    over them within 5% of the class mean over the band, and their rms within 3% of the band's closed form (the
    spread of that rms over such sets of eight was measured at 0.9%)."""
    spacing, band = 0.05, (0.011, 2.83)
    roads = [road.profile(road_class, 200_000, spacing, band, 2.0, seed=seed) for seed in range(8)]
    f, p = signal.welch(np.array(roads), fs=1 / spacing, nperseg=8192, axis=-1)
    inside = (f > 0.05) & (f < 2.5)
    assert np.mean(p.mean(axis=0)[inside] / road.psd(f[inside], road_class)) == pytest.approx(1.0, abs=0.05)
    assert math.sqrt(np.mean(np.var(roads, axis=1))) == pytest.approx(road.band_rms(road_class, band), rel=0.03)


@pytest.mark.parametrize("waviness", [1.0, 2.0, 3.0, 3.5])
@pytest.mark.parametrize("band", [(0.011, 2.83), (0.008, 2.83), (0.05, 9.9)])
def test_the_shaping_filter_has_the_iso_psd_over_the_band_and_nothing_outside(waviness, band):
    """The filter's PSD, 2 dx |H(n)|^2 from its taps zero-padded to 2^20 points (between its lines too), against
    ISO's Gd(n): within 2.5% averaged over the band's lowest and highest octave and 0.5% over those between;
    outside the band, past the few lines its taper rounds, below 1e-4 of ISO's extrapolation (8 lines out) and
    2e-9 (40 lines out), below the band as above it (a filter cut off sharply leaked 1/n^2: 1.56x the PSD at
    2-2.83 cycles/m for w = 3, 9x for w = 3.5, 1.2x above the band); its sum of squares the band's variance
    (the closed form) within 0.3% on ISO's band, 1.5% on one from 0.008 cycles/m."""
    spacing, k = 0.05, road.TAPS
    taps = road.filter_taps("D", spacing, band, waviness)
    n = np.fft.rfftfreq(1 << 20, spacing)
    psd = 2 * spacing * np.abs(np.fft.rfft(taps, 1 << 20)) ** 2
    iso = road.psd(np.maximum(n, 1e-9), "D", waviness)
    octaves = [band[0] * 2.0**i for i in range(int(np.log2(band[1] / band[0])))] + [band[1]]  # the last one longer
    for i, (lo, hi) in enumerate(itertools.pairwise(octaves)):
        inside = (n >= lo) & (n < hi)
        edge = i in (0, len(octaves) - 2)  # the taper rounds the band's edges over a few lines
        assert np.mean(psd[inside] / iso[inside]) == pytest.approx(1.0, abs=0.025 if edge else 0.005), (lo, hi)
    line = 1.0 / (k * spacing)
    for lines, limit in ((8, 1e-4), (40, 2e-9)):  # past the edge the taper rounds
        above, below = n > band[1] + lines * line, n < band[0] - lines * line
        assert np.max(psd[above] / iso[above]) < limit, lines
        assert not below.any() or np.max(psd[below] / iso[below]) < limit, lines
    variance = road.band_rms("D", band, waviness) ** 2  # the rounded lowest octave's share: more at a lower edge
    assert np.sum(taps**2) == pytest.approx(variance, rel=0.003 if band[0] >= 0.011 else 0.015)


def test_the_filters_lines_carry_each_cells_psd_integral_before_the_taper():
    """Its design, by quadrature: the untapered taps' DFT at line n_i = i / (K dx) is sqrt(integral of Gd over
    the cell [n_i -+ dn/2] within the band / (2 dx dn)) (the lines at both band edges, a middle one, one outside),
    and the taper is a Tukey window of 25% (scipy's, to 1e-12)."""
    from scipy import integrate
    from scipy.signal.windows import tukey

    spacing, band, k = 0.05, (0.011, 2.83), road.TAPS
    window = road.tukey(k, road.TAPER)
    np.testing.assert_allclose(window, tukey(k, 0.25), atol=1e-12)
    np.testing.assert_array_equal(road.filter_taps("D", spacing, band, 2.0), road.cell_response_taps(
        "D", spacing, band, 2.0) * window)  # fmt: skip
    taps = road.cell_response_taps("D", spacing, band, 2.0)
    response = np.fft.rfft(np.roll(taps, -k // 2)).real
    dn = 1.0 / (k * spacing)
    for i in (int(band[0] / dn), int(band[0] / dn) + 1, 1000, int(band[1] / dn), int(band[1] / dn) + 1, 3):
        lo, hi = max((i - 0.5) * dn, band[0]), min((i + 0.5) * dn, band[1])
        cell = integrate.quad(lambda x: road.psd(x, "D", 2.0), lo, hi)[0] if hi > lo else 0.0
        assert response[i] == pytest.approx(math.sqrt(cell / (2 * spacing * dn)), rel=1e-6, abs=1e-12), i


def test_a_band_ending_in_the_last_lines_cell_gives_that_line_its_part_and_the_taper_is_tukeys_at_any_fraction():
    """A band ending a quarter line below the grid's Nyquist frequency (the last line, 10 cycles/m at 0.05 m): the
    last line carries Gd's integral from its cell's lower edge to the band's end, the line before it its whole cell
    (quadrature, as the lines above). road.tukey is scipy's Tukey window for fractions whose half is no divisor
    of 1 too (0.3, 0.7), to 1e-12."""
    from scipy import integrate
    from scipy.signal.windows import tukey

    spacing, k = 0.05, road.TAPS
    dn = 1.0 / (k * spacing)
    top = (k // 2) * dn
    band = (0.011, top - 0.25 * dn)
    response = np.fft.rfft(np.roll(road.cell_response_taps("D", spacing, band, 2.0), -k // 2)).real
    for i, (lo, hi) in ((k // 2, (top - 0.5 * dn, band[1])), (k // 2 - 1, (top - 1.5 * dn, top - 0.5 * dn))):
        cell = integrate.quad(lambda x: road.psd(x, "D", 2.0), lo, hi)[0]
        assert response[i] == pytest.approx(math.sqrt(cell / (2 * spacing * dn)), rel=1e-6), i
    for fraction in (0.3, 0.7):
        np.testing.assert_allclose(road.tukey(1001, fraction), tukey(1001, fraction), atol=1e-12)


def test_the_road_is_the_noise_through_the_filter_across_chunk_boundaries():
    """Points straddling the first and second chunk boundaries against the convolution written out:
    h(m dx) = sum_j taps[j] w[m + K/2 - j] with w[i] the noise of block i // K (index i + K/2 ... as documented:
    noise index m + K - j of the concatenated blocks)."""
    k, seed, track = road.TAPS, 11, 1
    args = ("E", 0.05, (0.011, 2.83), 2.0)
    heights = road.profile(args[0], 3 * k, *args[1:], seed, track)
    taps = road.filter_taps(*args)
    noise = np.concatenate([road.noise_block(seed, track, b) for b in range(4)])
    for b in range(4):  # the documented seeding: block b of a track from (seed, 8608, track, b), unit normals
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 8608, track, b])))
        np.testing.assert_array_equal(noise[b * k : (b + 1) * k], rng.standard_normal(k))
    for m in (0, 1, k - 2, k - 1, k, k + 1, 2 * k - 1, 2 * k, 3 * k - 1):
        direct = sum(taps[j] * noise[m + k - j] for j in range(k))
        assert heights[m] == pytest.approx(direct, rel=1e-10, abs=1e-13), m
    assert np.std(heights) > 0.5 * road.band_rms("E", args[2])  # a real road, not zeros


def test_a_road_is_its_own_seeds_and_tracks():
    """Seeds and tracks give roads that do not correlate (|r| < 0.1 over 400 m); the same seed and track the same
    numbers, whatever the number of points asked for (none for 0); the default track is 0."""
    args = ("E", 0.05, (0.011, 2.83), 2.0)
    a = road.profile(args[0], road.TAPS, *args[1:], 3, 0)
    assert np.array_equal(a[:100], road.profile(args[0], 100, *args[1:], 3, 0))
    assert np.array_equal(a[:100], road.profile(args[0], 100, *args[1:], 3))  # the track defaults to 0 (left)
    assert road.profile(args[0], 0, *args[1:], 3).shape == (0,)  # no points asked for: none
    for other in (road.profile(args[0], road.TAPS, *args[1:], 4, 0), road.profile(args[0], road.TAPS, *args[1:], 3, 1)):
        assert abs(np.corrcoef(np.diff(a), np.diff(other))[0, 1]) < 0.1


def test_the_road_rate_is_the_derivative_of_the_road_height_each_station_sees():
    """Mid-segment of the road grid, where the interpolated height is linear: du/dt against the
    forward difference of u over a millionth of a segment (behind the ramp, the grid starts at x < 0)."""
    s = two_axis('kind = "terrain"\nroad_class = "E"\nspeed = 8.0', duration=3.0)
    r = RoadInput(s, VehicleSpec())
    assert r.grid[0] < 0.0
    for j, (_, x, _) in enumerate(r.stations[:2]):
        middle = r.grid[300:900] + 0.5 * r.SPACING
        t = (middle - x) / r.speed
        dt = 1e-6 * r.SPACING / r.speed
        u, du = r.at(t)
        later, _ = r.at(t + dt)
        np.testing.assert_allclose(du[:, j], (later[:, j] - u[:, j]) / dt, rtol=1e-5, atol=1e-9)
        assert np.std(du[:, j]) > 0.01  # a rough road: rates of cm/s


def test_the_road_grid_reaches_a_metre_past_the_front_station_at_the_end_of_every_run():
    """Durations across what used to be the grid's power-of-two steps: the last grid point kept is at least
    1 m beyond the front station's final position (else np.interp would hold the road flat there)."""
    import types

    terrain = two_axis('kind = "terrain"\nroad_class = "E"\nspeed = 8.0').hull
    front = max(VehicleSpec().station_x)
    for duration in (0.01, 23.0, 23.66, 23.67, 24.5, 600.0):
        r = RoadInput(types.SimpleNamespace(hull=terrain, seed=1, duration=duration), VehicleSpec())
        assert r.grid[-1] >= 8.0 * duration + front + 1.0 - 1e-9, duration


def test_a_seeds_road_is_one_road_whatever_the_runs_duration():
    """The roads of a 3 s and a 12 s run of one seed are the same sample by sample (they correlated 0.23 when
    the grid's length followed the duration), and so is the hull's motion over the first 3 s."""
    import types

    terrain = two_axis('kind = "terrain"\nroad_class = "E"\nspeed = 10.0').hull
    short, long = (RoadInput(types.SimpleNamespace(hull=terrain, seed=4, duration=d), VehicleSpec()) for d in (3, 12))
    assert len(long.grid) > len(short.grid)
    for side in "lr":
        np.testing.assert_array_equal(short.heights[side], long.heights[side][: len(short.heights[side])])
    hull = 'kind = "terrain"\nroad_class = "E"\nspeed = 10.0'
    three, twelve = (run(two_axis(hull, duration=d, seed=4)).trace for d in (3.0, 12.0))
    n = len(three.time)
    for name in ("hull_pitch_rate", "hull_roll_rate", "hull_bounce_velocity"):
        np.testing.assert_allclose(three.vehicle[name], twelve.vehicle[name][:n], rtol=0, atol=1e-12)


def test_a_run_longer_than_the_road_is_refused_naming_the_longest_run():
    """(2^20 x 0.05 m - 20 m of stations and margin - the 10 m ramp) / 10 m/s = 5239.88 s."""
    with pytest.raises(ScenarioError, match=r"duration: longer than the road \(got 6000 s at 10 m/s, expected at most "
                       r"5239\.88 s: every road is 52\.4 km long\)"):  # fmt: skip
        two_axis('kind = "terrain"\nspeed = 10.0', duration=6000.0)


def test_each_station_sees_the_road_x_over_v_before_the_pitch_axis():
    s = two_axis('kind = "terrain"\nroad_class = "E"\nspeed = 8.0\nramp = 0.0', duration=3.0)
    r = RoadInput(s, VehicleSpec())
    front = next(j for j, st in enumerate(r.stations) if st[0] == "station_l1")  # x = 2.25 m
    back = next(j for j, st in enumerate(r.stations) if st[0] == "station_l6")  # x = -2.25 m
    delay = 4.5 / 8.0
    t = np.linspace(1.0, 2.5, 1501)
    np.testing.assert_allclose(r.at(t)[0][:, back], r.at(t - delay)[0][:, front], rtol=0, atol=1e-15)
    u, du = r.at(t)
    eps = 1e-7  # du/dt is the exact derivative of the interpolated road (away from the grid's points)
    ahead = (r.at(t + eps)[0][:, front] - u[:, front]) / eps
    same_segment = np.searchsorted(r.grid, 8.0 * t + 2.25, "right") == np.searchsorted(
        r.grid, 8.0 * (t + eps) + 2.25, "right")  # between the same two grid points  # fmt: skip
    np.testing.assert_allclose(du[same_segment, front], ahead[same_segment], rtol=1e-4, atol=1e-9)
    assert np.std(u[:, front]) > 0.01  # a real class E road: centimetres


# --- the suspension --------------------------------------------------------------------------


def test_default_suspension_is_the_documented_one_hertz_pitch():
    tm = load_model(two_axis('kind = "terrain"'))
    pitch_inertia = tm.mass_matrix()[tm.vehicle_dofs[1], tm.vehicle_dofs[1]]
    assert pitch_inertia == pytest.approx(222_470, rel=1e-3)  # the number the defaults were computed from
    assert pitch_frequency(VehicleSpec(), pitch_inertia) == pytest.approx(1.0, abs=0.005)


def test_free_decay_matches_the_linear_modes_of_the_suspension(monkeypatch):
    """Flat road, the hull released pitched by 10 mrad: its pitch oscillation has the frequency and decay of
    the linear model's pitch mode (K, C from the stations; M from MuJoCo, turret and gun free), within 2%."""
    monkeypatch.setattr(road, "profile", lambda *args: np.zeros(args[1]))  # a flat road (args[1]: its points)
    s = two_axis('kind = "terrain"', duration=4.0)
    loop = ClosedLoop(s)
    tm, d = loop.turret, loop.data
    d.qpos[tm.vehicle_qpos[1]] = 0.01
    pitch = []
    with installed_callbacks(loop.passive, loop.control):
        for _ in range(40):
            loop.prepare_block(round(d.time / s.sim.timestep))
            mujoco.mj_step(loop.model, d, nstep=1000)
            pitch.append(float(d.qpos[tm.vehicle_qpos[1]]))
    pitch = np.array(pitch)
    _, k, c = suspension_matrices(VehicleSpec())
    mass = effective_mass(tm)
    state = np.block([[np.zeros((3, 3)), np.eye(3)], [-np.linalg.solve(mass, k), -np.linalg.solve(mass, c)]])
    modes = np.linalg.eigvals(state)
    pitch_mode = min((m for m in modes if m.imag > 0), key=lambda m: abs(m.imag - 2 * np.pi))
    t = 0.1 * np.arange(1, 41)
    a, b = np.linalg.lstsq(  # fit theta = exp(sigma t) (A cos(w t) + B sin(w t)) with the mode's w, sigma
        np.column_stack([np.exp(pitch_mode.real * t) * np.cos(pitch_mode.imag * t),
                         np.exp(pitch_mode.real * t) * np.sin(pitch_mode.imag * t)]), pitch, rcond=None)[0]  # fmt: skip
    fitted = np.exp(pitch_mode.real * t) * (a * np.cos(pitch_mode.imag * t) + b * np.sin(pitch_mode.imag * t))
    assert np.max(np.abs(pitch - fitted)) < 0.02 * 0.01
    assert pitch_mode.imag / (2 * np.pi) == pytest.approx(0.96, abs=0.05)  # near 1 Hz, damped
    assert -pitch_mode.real / abs(pitch_mode) == pytest.approx(0.3, abs=0.02)  # damping ratio near 0.3


def linear_hull_rms(vehicle: VehicleSpec, mass: np.ndarray, speed: float, road_class: str = "E") -> np.ndarray:
    """Bounce velocity, pitch and roll rate and bounce acceleration rms of the linear model (K, C from the
    stations, M from MuJoCo) excited through every station's delay x_j / speed by independent tracks of the
    class PSD, each station seeing it through a moving average of ``contact_length``: PSD x sinc(n L)^2."""
    jac, k, c = suspension_matrices(vehicle)
    stations = vehicle.stations()
    f = np.linspace(speed * 0.011, speed * 2.83, 3000)
    psd = np.zeros((len(f), 4))
    for side in ("l", "r"):
        rows = [i for i, st in enumerate(stations) if st[0][8] == side]
        for i, fi in enumerate(f):
            w = 2 * np.pi * fi
            force = sum(jac[j] * (vehicle.spring + 1j * w * vehicle.damper) * np.exp(1j * w * stations[j][1] / speed)
                        for j in rows)  # fmt: skip
            x = np.linalg.solve(k - w * w * mass + 1j * w * c, force)
            road_psd = road.psd(fi / speed, road_class) / speed * np.sinc(fi / speed * vehicle.contact_length) ** 2
            psd[i, :3] += w * w * np.abs(x) ** 2 * road_psd
            psd[i, 3] += w**4 * np.abs(x[0]) ** 2 * road_psd
    return np.sqrt(np.trapezoid(psd, f, axis=0))


@functools.cache
def class_e_hull(contact_length: float) -> tuple[np.ndarray, float, Any]:
    """(bounce velocity, pitch and roll rate, bounce acceleration rms over eight road seeds, 15 s each from 2 s;
    the mean lift-off fraction; the scenario) on class E at 10 m/s. One seed's pitch rate rms over its 150 m
    scatters by 10-15% (the road is Gaussian); eight make it 4-5%."""
    sims, lifted = [], []
    for seed in range(1, 9):
        s = two_axis('kind = "terrain"\nroad_class = "E"\nspeed = 10.0', duration=15.0, start=2.0, seed=seed,
                     extra=f"[vehicle]\ncontact_length = {contact_length}\n")  # fmt: skip
        h = run(s).metrics["hull"]
        sims.append([h["bounce_velocity_rms"], h["pitch_rate_rms"], h["roll_rate_rms"], h["bounce_acceleration_rms"]])
        lifted.append(h["lift_off_fraction"])
    return np.sqrt(np.mean(np.square(sims), axis=0)), float(np.mean(lifted)), s


def test_hull_rates_on_a_class_e_road_match_the_linear_frequency_domain_prediction():
    """Bounce velocity, pitch and roll rate rms over eight road seeds (15 s each, from 2 s) against the linear
    model excited by the class E PSD through every station's delay, independent tracks (within 12%; the
    wheels are off the road 2% of the time, which the linear model ignores)."""
    sim, lifted, s = class_e_hull(0.0)
    predicted = linear_hull_rms(VehicleSpec(), effective_mass(load_model(s)), 10.0)
    np.testing.assert_allclose(sim[:3], predicted[:3], rtol=0.12)
    assert predicted[1] == pytest.approx(0.07, rel=0.1)  # NOTES: about 0.07 rad/s pitch on class E at 10 m/s
    assert 0.0 < lifted < 0.05


@pytest.mark.parametrize("contact_length", [0.0, 1.0])
def test_the_bounce_acceleration_with_and_without_bridging_matches_its_linear_prediction(contact_length):
    """The hull's bounce acceleration rms on class E at 10 m/s against the linear model whose road PSD is
    multiplied by sinc(n L)^2 (within 15%; measured 1.22 against 1.24 m/s^2 point-contact, 0.55 against
    0.51 over 1 m): bridging removes most of it, the damper's direct path above 5 Hz."""
    sim, lifted, s = class_e_hull(contact_length)
    predicted = linear_hull_rms(VehicleSpec(contact_length=contact_length), effective_mass(load_model(s)), 10.0)
    assert sim[3] == pytest.approx(predicted[3], rel=0.15)
    point = linear_hull_rms(VehicleSpec(), effective_mass(load_model(s)), 10.0)[3]
    if contact_length:  # the prediction itself moves: a check that could not pass with the point contact's
        assert predicted[3] < 0.5 * point and sim[3] < 0.5 * class_e_hull(0.0)[0][3]
        assert lifted < 0.5 * class_e_hull(0.0)[1]  # and the smoother road lifts the wheels less


# --- track bridging: the moving average -------------------------------------------------------


def cosine_road(monkeypatch, n: float) -> None:
    """Every generated road becomes cos(2 pi n s') on the grid (s' from the profile's start)."""
    monkeypatch.setattr(road, "profile", lambda *args: np.cos(2 * np.pi * n * RoadInput.SPACING
                                                               * np.arange(RoadInput.SAMPLES)))  # fmt: skip


@pytest.mark.parametrize(("n", "contact_length"), [(0.3, 1.0), (0.75, 1.0), (1.0, 1.0), (1.5, 1.0), (2.5, 1.0),
                                                   (1.0, 0.6), (2.0, 0.05), (0.4, 2.0)])  # fmt: skip
def test_a_moving_average_passes_a_cosine_road_with_the_sinc_gain(monkeypatch, n, contact_length):
    """A cosine road of n cycles/m: the averaged station's height and rate are the point contact's times
    sinc(n L) (numpy's normalized sinc: 0 at n L = 1, -0.21 at 1.5), with no phase shift (the average is
    centred). Both see the same interpolated grid; the ratio of their components at n is the average's own
    gain, over 40 whole periods sampled off the grid."""
    cosine_road(monkeypatch, n)
    s = two_axis('kind = "terrain"\nspeed = 10.0\nramp = 0.0', duration=30.0)
    point, averaged = (RoadInput(s, VehicleSpec(contact_length=c)) for c in (0.0, contact_length))
    length = 40 / n
    samples = int(length / 0.0037)
    distance = 5.0 + (np.arange(samples) + 0.5) * length / samples  # where the front station is (m)
    times = (distance - 2.25) / 10.0
    phasor = np.exp(-2j * np.pi * n * distance)
    # the height within 1e-5 (measured 4e-7); the point's rate is a staircase whose images leak 6e-4
    for which, tolerance in ((0, 1e-5), (1, 2e-3)):  # height, rate
        p, a = (2 * np.mean(r.at(times)[which][:, 0] * phasor) for r in (point, averaged))
        assert abs(p) > 0.9 * (1.0 if which == 0 else 2 * np.pi * n * 10.0)
        gain = a / p
        assert gain.real == pytest.approx(np.sinc(n * contact_length), abs=tolerance), which
        assert abs(gain.imag) < tolerance, which


def test_the_averaged_road_has_the_point_roads_psd_times_sinc_squared():
    """The generated class E road over 3 km, seen by the front station with and without a 1 m contact,
    sampled off the grid: the transfer estimate (cross-spectrum over the point's spectrum, Welch) is
    sinc(n L) and the PSD ratio sinc(n L)^2 over the band, within 0.02."""
    s = two_axis('kind = "terrain"\nroad_class = "E"\nspeed = 10.0', duration=320.0)
    point, averaged = (RoadInput(s, VehicleSpec(contact_length=c)) for c in (0.0, 1.0))
    spacing = 0.0137  # m between samples: off the 0.05 m grid
    distance = 20.0 + spacing * np.arange(int(3000 / spacing))
    times = (distance - 2.25) / 10.0
    (u_point, du_point), (u_avg, du_avg) = ((u[:, 0], du[:, 0]) for u, du in (point.at(times), averaged.at(times)))
    n, p_point = signal.welch(u_point, fs=1 / spacing, nperseg=1 << 14)
    _, p_avg = signal.welch(u_avg, fs=1 / spacing, nperseg=1 << 14)
    _, cross = signal.csd(u_point, u_avg, fs=1 / spacing, nperseg=1 << 14)
    band = (n > 0.05) & (n < 2.7)
    np.testing.assert_allclose((cross / p_point)[band].real, np.sinc(n[band]), atol=0.02)
    np.testing.assert_allclose((p_avg / p_point)[band], np.sinc(n[band]) ** 2, atol=0.02)
    # the height is the long waves' (1.5% less), the rate the short ones' (the ISO rate spectrum is flat)
    assert np.std(du_avg) < 0.7 * np.std(du_point)


def test_the_averaged_road_is_the_mean_of_the_interpolated_road_and_its_rate_the_derivative():
    """Against a brute-force average of np.interp over 2001 points across the contact, and the rate against
    the forward difference of the averaged height over 1e-5 m (the average is smooth: no grid-segment
    restriction as for the point contact), for both tracks, at the front and the rear station."""
    s = two_axis('kind = "terrain"\nroad_class = "E"\nspeed = 8.0', duration=3.0)
    r = RoadInput(s, VehicleSpec(contact_length=0.8))
    assert r.grid[0] <= min(VehicleSpec().station_x) - 10.0 - 0.4  # the rear contact's end is on the grid
    t = np.linspace(0.0, 3.0, 397)
    u, du = r.at(t)
    dt = 1e-5 / 8.0
    later, _ = r.at(t + dt)
    for j, (name, x, _) in enumerate(r.stations):
        if name[-1] not in "16":
            continue
        s_mid = 8.0 * t + x
        across = s_mid[:, None] + np.linspace(-0.4, 0.4, 2001)[None, :]
        brute = np.trapezoid(np.interp(across, r.grid, r.heights[name[8]]), dx=0.8 / 2000, axis=1) / 0.8
        np.testing.assert_allclose(u[:, j], brute, rtol=0, atol=1e-8, err_msg=name)
        np.testing.assert_allclose(du[:, j], (later[:, j] - u[:, j]) / dt, rtol=1e-4, atol=2e-5, err_msg=name)
        assert np.std(du[t > 1.5, j]) > 0.01, name  # a rough road: rates of cm/s


# --- lift-off -----------------------------------------------------------------------------------


def station_forces(backend: str, lift_off: bool, road_class: str = "G", speed: float = 15.0, duration: float = 1.5):
    """Step a run one MuJoCo step at a time and read, per step and station, the force MuJoCo applied along the
    station's tendon (the road actuator's, minus the tendon's spring k L and damper c dL, all of the step's
    start), the force a glued wheel would apply, and the stations_lifted column: (applied, glued, column)."""
    from contextlib import nullcontext

    o = {
        "hull.road_class": road_class,
        "hull.speed": speed,
        "vehicle.lift_off": lift_off,
        "sim.backend": backend,
        "vehicle.contact_length": 0.0,
    }  # point contacts: the roughest input
    s = load_scenario(SCENARIOS / "two_axis_terrain.toml", o, duration=duration)
    loop = ClosedLoop(s)
    m, d, vehicle, native = loop.model, loop.data, loop.vehicle, loop.native
    assert loop.backend == backend
    first, width, tendon = vehicle.road_first, vehicle.road_width, vehicle.station_tendons[0]
    k, c = s.vehicle.spring, s.vehicle.damper
    applied, glued, column = [], [], []
    passive, control = (native.passive, native.control) if native else (loop.passive, loop.control)
    with installed_callbacks(passive, control), native.active() if native else nullcontext():
        for step in range(loop.n_steps):
            i = step % loop.steps_per_block
            if i == 0:
                loop.prepare_block(step)
            mujoco.mj_step(m, d)
            if native is not None:
                native.check()
            spring_damper = k * d.ten_length[tendon : tendon + width] + c * d.ten_velocity[tendon : tendon + width]
            applied.append(d.actuator_force[first : first + width] - spring_damper)
            glued.append(vehicle.road_block[i * width : (i + 1) * width] - spring_damper)
            column.append(loop.block.vehicle["stations_lifted"][i])
    return np.array(applied), np.array(glued), np.array(column)


@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_no_station_ever_pulls_the_hull_toward_the_road(backend):
    """Class G at 15 m/s: a glued wheel would pull the hull down with up to hundreds of kN at a third of the
    station-steps; with lift-off no station's net force is ever below zero (beyond rounding), a station in
    contact gets exactly the glued force, and the column counts the stations off the road at every step.
    The same inspection with lift_off = false finds the pull."""
    if backend == "compiled":
        pytest.importorskip("numba")
    applied, glued, column = station_forces(backend, lift_off=True)
    off = glued < 0.0
    assert off.mean() > 0.3
    assert applied.min() >= -1e-6  # N: measured -1.5e-11
    np.testing.assert_allclose(applied[off], 0.0, atol=1e-6)
    np.testing.assert_allclose(applied[~off], glued[~off], rtol=1e-9, atol=1e-6)
    np.testing.assert_array_equal(column, off.sum(axis=1))
    applied, glued, column = station_forces(backend, lift_off=False)
    assert applied.min() < -1e5  # the glued wheel pulls with more than 100 kN
    np.testing.assert_allclose(applied, glued, rtol=1e-9, atol=1e-6)
    np.testing.assert_array_equal(column, (glued < 0.0).sum(axis=1))


def test_wheels_lift_off_on_a_rough_road_and_nothing_changes_while_they_stay_on_a_smooth_one():
    """Class C at 10 m/s: no station ever leaves the road, and the run is bit for bit the glued suspension's
    (lift-off changes nothing while every station is in contact). Class F at 15 m/s: stations leave the road
    (hull.lift_off_fraction > 0, the column's mean over the window per station) and the hull moves otherwise
    than glued; glued, the same fraction counts the stations that pull."""

    def both(hull: str):
        return [run(two_axis(hull, duration=2.5, start=1.0, extra=f"[vehicle]\nlift_off = {flag}\n"))
                for flag in ("true", "false")]  # fmt: skip

    free, glued = both('kind = "terrain"\nroad_class = "C"\nspeed = 10.0')
    assert free.metrics["hull"]["lift_off_fraction"] == glued.metrics["hull"]["lift_off_fraction"] == 0.0
    for (name, a), (_, b) in zip(free.trace.columns(), glued.trace.columns(), strict=True):
        assert a.tobytes() == b.tobytes(), name
    free, glued = both('kind = "terrain"\nroad_class = "F"\nspeed = 15.0')
    window = free.trace.time >= 1.0 - 1e-12
    for result in (free, glued):
        fraction = result.metrics["hull"]["lift_off_fraction"]
        assert fraction > 0.01
        assert fraction == pytest.approx(np.mean(result.trace.vehicle["stations_lifted"][window]) / 12, rel=1e-12)
    assert free.metrics["hull"]["bounce_acceleration_rms"] != glued.metrics["hull"]["bounce_acceleration_rms"]
    prescribed = run(two_axis('kind = "prescribed"', duration=0.05)).metrics["hull"]
    assert prescribed["lift_off_fraction"] is None  # no suspension, no wheels


# --- kinematics: what a passive turret and gun pick up ------------------------------------


@pytest.mark.parametrize("motion", ["roll", "pitch", "bounce", "yaw"])
def test_a_frictionless_passive_turret_and_gun_keep_their_attitude_up_to_the_mass_coupling(motion):
    """Prescribed hull motion, ideal bearings, no motors: the azimuth joint keeps its generalized momentum
    M_az . qdot = 0, so the turret's inertial rate about its axis is -M[az, hull] qdot_hull / M[az, az] (0
    for yaw, pitch and bounce; 0.48% of the roll rate with the balanced turret), and the balanced gun
    stays still about its trunnion."""
    unit = "0.1" if motion == "bounce" else "0.06"
    hull = f'kind = "prescribed"\n{motion}_amplitude = [{unit}]\n{motion}_frequency = [1.3]'
    result = run(two_axis(hull).replace_axis("azimuth", reference="turret"))  # the turret's own rate
    tr = result.trace
    tm = load_model(result.scenario)
    m = tm.mass_matrix()
    az = tm.axis("azimuth").dof
    v = tr.vehicle
    rates = {"bounce": v["hull_bounce_velocity"], "pitch": v["hull_pitch_rate"], "roll": v["hull_roll_rate"]}
    leak = -sum(m[az, dof] * rates[name] for name, dof in zip(("bounce", "pitch", "roll"), tm.vehicle_dofs,
                                                                strict=True)) / m[az, az]  # fmt: skip
    turret = tr.axes["azimuth"].rate
    # M at the rest pose: the pose's change over the run moves the leak by 0.05% of it (measured 1.3e-7 rad/s)
    np.testing.assert_allclose(turret, leak, atol=5e-7)
    if motion == "roll":
        assert np.max(np.abs(turret)) == pytest.approx(100 / 20686 * 0.06, rel=0.02)
    gun = np.max(np.abs(tr.axes["elevation"].rate))
    if motion in ("pitch", "bounce"):  # translation and pitch do not torque a balanced gun about its trunnion
        assert gun < 1e-6 * float(unit)  # measured 5e-8 of it
    else:  # roll and yaw turn it only through second-order (gyroscopic) terms: measured 2.8e-4 of the roll rate
        assert gun < 1e-3 * float(unit)


@pytest.mark.parametrize("elevation", [0.0, 0.2])
def test_the_bore_traverse_rate_picks_up_sin_el_times_the_turret_roll_rate(elevation):
    """Gun at elevation el on a rolling, yawing hull: the gun's rate about its own z (the bore's traverse
    direction) is -sin(el) p + cos(el) r for the turret's roll rate p and azimuth rate r, so a perfectly
    stabilized azimuth (r = 0) still leaves -sin(el) p in the line of sight."""
    hull = 'kind = "prescribed"\nroll_amplitude = [0.06]\nroll_frequency = [1.3]\nyaw_amplitude = [0.05]\n' \
           'yaw_frequency = [0.7]'  # fmt: skip
    s = two_axis(hull, extra=f"[gun]\nelevation0 = {elevation}\n")
    loop = ClosedLoop(s)
    m, d = loop.model, loop.data
    gun = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "gun_gyro")]
    turret = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "turret_gyro")]
    worst, seen = 0.0, 0.0
    with installed_callbacks(loop.passive, loop.control):
        for _ in range(20):
            loop.prepare_block(round(d.time / s.sim.timestep))
            mujoco.mj_step(m, d, nstep=500)
            mujoco.mj_forward(m, d)  # sensors of the new state (after mj_step they hold the step's start)
            el = d.qpos[loop.turret.axis("elevation").qpos]
            p, r = d.sensordata[turret], d.sensordata[turret + 2]
            worst = max(worst, abs(d.sensordata[gun + 2] - (-math.sin(el) * p + math.cos(el) * r)))
            seen = max(seen, abs(math.sin(el) * p))
    assert worst < 1e-12
    assert (seen > 1e-3) == (elevation > 0)


# --- gun unbalance -------------------------------------------------------------------------


def test_the_unbalance_torque_is_m_e_a_z_from_the_trunnion_accelerometer():
    """Passive, frictionless gun with its centre of mass 0.1 m ahead of the trunnion and the equilibrator on,
    on a heaving and pitching hull: J dw/dt of the gun about the trunnion equals -m e (f_z - g cos(el)), f_z
    the trunnion accelerometer's specific force along the gun's z (the static m e g cos(el) cancelled)."""
    hull = 'kind = "prescribed"\nbounce_amplitude = [0.15]\nbounce_frequency = [1.5]\npitch_amplitude = [0.03]\n' \
           'pitch_frequency = [0.9]'  # fmt: skip
    s = two_axis(hull, duration=2.0, extra="[gun]\nunbalance = 0.1\nequilibrator = true\n")
    result = run(s)
    tr = result.trace
    tm = load_model(s)
    inertia = tm.axis("elevation").inertia
    assert inertia == pytest.approx(3400 + 2000 * 0.1**2, rel=1e-9)  # parallel axis: J grows by m e^2
    el = tr.axes["elevation"]
    accel = np.gradient(el.rate, s.sim.period)
    f_z = tr.vehicle["trunnion_accel_z"]
    torque = -2000 * 0.1 * (f_z - 9.81 * np.cos(tr.vehicle["elevation_joint"]))
    inside = slice(200, -200)
    assert np.std(torque[inside]) > 100.0  # hundreds of N m: the dynamic unbalance is real
    np.testing.assert_allclose(inertia * accel[inside], torque[inside], atol=0.02 * np.max(np.abs(torque)))


def test_an_axis_without_tables_is_an_ideal_passive_bearing_from_the_first_sample():
    tr = run(two_axis('kind = "prescribed"', duration=0.05)).trace
    for name in ("azimuth", "elevation"):
        a = tr.axes[name]
        assert not np.any(a.friction) and not np.any(a.control), name


def test_each_axis_angle_is_the_sum_of_its_earlier_rates_across_blocks():
    """Two-axis axes integrate their pointing angle per block: angle[k] = T sum_{j<k} v[j], by hand over
    two blocks (1 s each)."""
    tr = run(two_axis('kind = "terrain"', duration=1.3)).trace
    for name in ("azimuth", "elevation"):
        a = tr.axes[name]
        expected = 1e-4 * np.concatenate([[0.0], np.cumsum(a.rate)[:-1]])
        np.testing.assert_allclose(a.angle, expected, rtol=1e-9, atol=1e-15, err_msg=name)
        assert np.max(np.abs(a.angle)) > 1e-7, name  # the axis moved


def test_the_recorded_bore_is_the_guns_unit_x_axis():
    """Yaw-only hull (no pitch or roll): the bore's vertical component is sin(elevation joint)."""
    s = two_axis('kind = "prescribed"\nyaw_amplitude = [0.2]\nyaw_frequency = [0.5]', duration=0.3,
                 extra="[gun]\nelevation0 = 0.3\n")  # fmt: skip
    v = run(s).trace.vehicle
    np.testing.assert_allclose(v["bore_x"] ** 2 + v["bore_y"] ** 2 + v["bore_z"] ** 2, 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v["bore_z"], np.sin(v["elevation_joint"]), rtol=0, atol=1e-12)
    assert v["bore_z"][0] == pytest.approx(math.sin(0.3), abs=1e-12)


def test_the_road_speed_is_10_m_per_s_unless_given():
    assert two_axis('kind = "terrain"').hull.speed == 10.0  # README: speed m/s (default 10)


def test_the_equilibrator_is_on_unless_switched_off():
    assert two_axis('kind = "prescribed"', extra="[gun]\nunbalance = 0.1\n").gun.equilibrator  # README: true by default


def test_without_the_equilibrator_the_static_moment_m_e_g_remains():
    s = two_axis('kind = "prescribed"', duration=0.2, extra="[gun]\nunbalance = 0.1\nequilibrator = false\n")
    el = run(s).trace.axes["elevation"]
    inertia = load_model(s).axis("elevation").inertia
    accel = (el.rate[100] - el.rate[50]) / (50 * s.sim.period)
    assert inertia * accel == pytest.approx(-2000 * 0.1 * 9.81, rel=0.01)  # muzzle-heavy: it drops


# --- the paper's turret is unchanged --------------------------------------------------------


@pytest.mark.parametrize("name", ["paper_fig3", "paper_fig3_noisefree", "paper_fig5", "paper_fig5_noisefree"])
def test_the_paper_scenarios_give_the_metrics_of_the_one_axis_loop_before_the_axes_refactor(name):
    """Metrics recorded with the one-axis loop before it became per-axis (tests/data/...): identical, bit for
    bit, on numpy >= 2.3, whose float sums made the file. numpy < 2.3 rounds its sums differently (the
    trajectory is the same; measured at most 8e-16 relative on the reduced metrics), so there within 1e-14."""
    before = json.loads((ROOT / "tests" / "data" / "paper_metrics_before_axes.json").read_text())[name]
    now = run(SCENARIOS / f"{name}.toml").metrics
    exact = tuple(int(part) for part in np.__version__.split(".")[:2]) >= (2, 3)
    for key, value in before.items():
        assert now[key] == value if exact else _within(now[key], value, 1e-14), key


def _within(now: Any, before: Any, rel: float) -> bool:
    """``now`` equals ``before`` (nested dicts and lists alike), each float within ``rel`` relative."""
    if isinstance(before, dict):
        return (
            isinstance(now, dict)
            and now.keys() == before.keys()
            and all(_within(now[k], v, rel) for k, v in before.items())
        )
    if isinstance(before, list):
        return isinstance(now, list) and len(now) == len(before) and all(map(_within, now, before, [rel] * len(now)))
    if isinstance(before, float):
        return isinstance(now, float) and abs(now - before) <= rel * abs(before)
    return now == before


# --- validation of the two-axis keys ------------------------------------------------------

BAD = [
    ("[gun]\nunbalance = 3.0\n", "gun.unbalance: out of range"),
    ("[gun]\nelevation0 = 2.0\n", "gun.elevation0: out of range"),
    ("[vehicle]\nspring = 0.0\n", "vehicle.spring: out of range"),
    ("[vehicle]\nstation_x = [1.0]\n", "vehicle.station_x: needs stations at two different x"),
    ("[vehicle]\nstation_x = [1.0, 1.0]\n", "vehicle.station_x: needs stations at two different x"),
    ("[vehicle]\ncontact_length = -0.1\n", "vehicle.contact_length: out of range"),
    ("[vehicle]\ncontact_length = 0.049\n", "vehicle.contact_length: out of range (got 0.049, expected 0 or 0.05"),
    ("[vehicle]\ncontact_length = 2.001\n", "vehicle.contact_length: out of range (got 2.001, expected 0 or 0.05"),
    ("[vehicle]\nlift_off = 1\n", "vehicle.lift_off: "),
    ("[azimuth]\nfrictoin = {}\n", "azimuth.frictoin: unknown key"),
    ('[friction]\nkind = "paper"\n', "friction: belongs to an axis in a two-axis model"),
    ("[azimuth.controller]\ntorque_limit = -5.0\n", "azimuth.controller.torque_limit: out of range"),
]


@pytest.mark.parametrize(("extra", "words"), BAD, ids=[b[1].split(":")[0] for b in BAD])
def test_two_axis_keys_are_validated_with_one_line_each(extra, words):
    with pytest.raises(ScenarioError) as exc:
        two_axis('kind = "terrain"', extra=extra)
    assert any(words in line for line in exc.value.problems), exc.value.problems


def test_the_solver_sees_a_linear_spring_and_damper_per_station():
    """What MuJoCo compiled: each station's tendon has the spring and damper and no higher-order terms."""
    s = two_axis('kind = "terrain"', extra="[vehicle]\nspring = 2.5e5\ndamper = 3.0e4\n")
    model = ClosedLoop(s).model
    stations = [i for i in range(model.ntendon) if model.tendon(i).name.startswith("station_")]
    assert len(stations) == 12
    for i in stations:
        assert (model.tendon_stiffness[i], model.tendon_damping[i]) == (2.5e5, 3.0e4), i
        assert not np.any(model.tendon_stiffnesspoly[i]) and not np.any(model.tendon_dampingpoly[i]), i


@pytest.mark.parametrize(("elevation0", "ok"), [(-0.5, True), (0.7, True), (-0.5001, False), (0.7001, False)])
def test_the_initial_elevation_range_includes_its_ends(elevation0, ok):
    extra = f"[gun]\nelevation0 = {elevation0}\n"
    if ok:
        assert two_axis('kind = "prescribed"', extra=extra).gun.elevation0 == elevation0
    else:
        with pytest.raises(ScenarioError, match=r"gun\.elevation0: out of range"):
            two_axis('kind = "prescribed"', extra=extra)


def test_two_stations_at_different_x_are_the_smallest_suspension():
    s = two_axis('kind = "terrain"', extra="[vehicle]\nstation_x = [1.5, -1.5]\n")
    assert [name for name, _, _ in s.vehicle.stations()] == ["station_l1", "station_l2", "station_r1", "station_r2"]


HULL_BAD = [
    ('kind = "prescribed"\npitch_amplitude = [0.1, 0.1]\npitch_frequency = [1.0]',
     "hull.pitch_frequency: length differs from pitch_amplitude (got 1 values, expected 2)"),
    ('kind = "prescribed"\nroll_amplitude = [0.1]\nroll_frequency = [1.0]\nroll_phase = [0.0, 1.0]',
     "hull.roll_phase: length differs from roll_amplitude (got 2 values, expected 1)"),
    ('kind = "prescribed"\nbounce_amplitude = [0.1]\nbounce_frequency = [5000.0]',
     "hull.bounce_frequency: above the Nyquist frequency of the timestep (got 5000 Hz, expected < 5000 Hz)"),
    ('kind = "terrain"\nyaw_amplitude = [0.1]\nyaw_frequency = [1.0, 2.0]',
     "hull.yaw_frequency: length differs from yaw_amplitude (got 2 values, expected 1)"),
    ('kind = "terrain"\nband = [0.0, 2.0]', "hull.band: expected [low, high] with 0.008 <= low < high < 10"),
    ('kind = "terrain"\nband = [0.1, 2.0, 3.0]', "hull.band: expected [low, high] with 0.008 <= low < high < 10"),
    ('kind = "terrain"\nband = [2.0, 0.1]', "hull.band: expected [low, high] with 0.008 <= low < high < 10"),
    ('kind = "terrain"\nband = [2.0, 2.0]', "hull.band: expected [low, high] with 0.008 <= low < high < 10"),
    ('kind = "terrain"\nband = [0.1, 10.5]', "hull.band: expected [low, high] with 0.008 <= low < high < 10"),
    ('kind = "terrain"\nband = [0.011, 10.0]', "hull.band: expected [low, high] with 0.008 <= low < high < 10"),
    ('kind = "terrain"\nband = [0.002, 2.83]', "hull.band: expected [low, high] with 0.008 <= low < high < 10"),
    ('kind = "terrain"\nspeed = 40.5', "hull.speed: out of range (got 40.5, expected <= 40 m/s)"),
]  # fmt: skip


@pytest.mark.parametrize(("hull", "words"), HULL_BAD, ids=[b[1].split(":")[0] + str(i) for i, b in enumerate(HULL_BAD)])
def test_vehicle_hull_cross_checks_name_the_field(hull, words):
    with pytest.raises(ScenarioError) as exc:
        two_axis(hull)
    assert any(line.endswith(words) or f": {words}" in line for line in exc.value.problems), exc.value.problems


def test_vehicle_hull_limits_are_inclusive_where_documented():
    """Just under Nyquist, a band from the lowest edge the road's filter carries to just under its grid's Nyquist
    frequency (10 cycles/m: a band up to 10 was accepted and then failed in the generator), 40 m/s and harmonics
    peaking at exactly 10 rad/s are accepted, and such a road is generated."""
    two_axis('kind = "prescribed"\nbounce_amplitude = [0.01]\nbounce_frequency = [4999.0]')
    two_axis('kind = "prescribed"\npitch_amplitude = [6.0, 4.0]\npitch_frequency = [1.0, 2.0]')
    s = two_axis('kind = "terrain"\nband = [0.008, 9.999]\nspeed = 40.0', duration=0.5)
    assert np.std(RoadInput(s, VehicleSpec()).heights["l"]) > 0.0


def test_the_lowest_band_edge_a_scenario_accepts_is_the_one_the_road_filter_documents():
    """road.MIN_BAND is the lowest band edge the filter carries: a terrain band from it is accepted (and its filter
    built), one from 1% below it is refused naming hull.band."""
    two_axis(f'kind = "terrain"\nband = [{road.MIN_BAND}, 2.83]', duration=0.5)
    with pytest.raises(ScenarioError, match=r"hull\.band: expected"):
        two_axis(f'kind = "terrain"\nband = [{0.99 * road.MIN_BAND}, 2.83]', duration=0.5)


def test_a_band_up_to_the_grids_nyquist_frequency_is_refused_and_the_cached_filters_are_read_only():
    """The band must end below 1 / (2 spacing) (the filter's last line): at 0.5 m spacing a band up to 1 cycle/m is
    a ValueError naming both, one up to 0.99 builds. The cached taps and spectrum cannot be written (a caller's
    change would reach every later road)."""
    with pytest.raises(ValueError, match=r"band up to 1\.0 cycles/m needs a grid finer than 0\.5 m"):
        road.cell_response_taps("D", 0.5, (0.011, 1.0), 2.0)
    assert road.cell_response_taps("D", 0.5, (0.011, 0.99), 2.0).shape == (road.TAPS,)
    args = ("D", 0.05, (0.011, 2.83), 2.0)
    for cached in (road.filter_taps(*args), road._filter_spectrum(*args)):
        with pytest.raises(ValueError, match="read-only"):
            cached[0] = 1.0


def test_prescribed_vehicle_motion_needs_the_two_axis_model():
    base = (SCENARIOS / "paper_fig3.toml").read_text().split("[hull]")[0]
    with pytest.raises(ScenarioError) as exc:
        scenario_from_text(base + '[hull]\nkind = "prescribed"\npitch_amplitude = [0.1]\npitch_frequency = [1.0]\n',
                           "x.toml")  # fmt: skip
    assert exc.value.problems == [
        'x.toml: hull: pitch, roll and bounce need the two-axis vehicle (sim.model = "turret_two_axis")'
    ]
    scenario_from_text(base + '[hull]\nkind = "prescribed"\nyaw_amplitude = [0.1]\nyaw_frequency = [1.0]\n', "x.toml")
    with pytest.raises(ScenarioError) as exc:
        scenario_from_text(base + '[hull]\nkind = "terrain"\n', "x.toml")
    assert 'x.toml: hull: terrain needs the two-axis vehicle (sim.model = "turret_two_axis")' in exc.value.problems


def test_vehicle_hulls_and_tables_need_the_two_axis_model():
    base = (SCENARIOS / "paper_fig3.toml").read_text()
    with pytest.raises(ScenarioError, match="terrain needs the two-axis vehicle"):
        scenario_from_text(base.split("[hull]")[0] + '[hull]\nkind = "terrain"\n', "x.toml")
    with pytest.raises(ScenarioError, match=r"elevation: not in a one-axis model"):
        scenario_from_text(base + "\n[elevation]\n", "x.toml")
    with pytest.raises(ScenarioError, match=r"hull\.road_class: unknown value"):
        two_axis('kind = "terrain"\nroad_class = "Z"')


def test_a_recording_must_cover_the_run(tmp_path):
    path = tmp_path / "short.csv"
    path.write_text("time,yaw_rate,pitch_rate,roll_rate\n0,0,0,0\n1,0.01,0.01,0.01\n")
    with pytest.raises(ScenarioError, match="does not cover the run"):
        two_axis(f'kind = "recorded"\npath = "{path}"', duration=2.0)
    path.write_text("time,yaw_rate,pitch_rate\n0,0,0\n")
    with pytest.raises(ScenarioError, match="missing columns roll_rate"):
        two_axis(f'kind = "recorded"\npath = "{path}"', duration=2.0)
    shipped = load_scenario(SCENARIOS / "two_axis_recorded.toml", duration=1.0)
    assert shipped.hull.covers(11.99)


HEADER = "time,yaw_rate,pitch_rate,roll_rate\n"


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ("0,0,0,0\n1,0.01,0,0\n", None),  # two rows that cover the run: enough
        ("0,0,0,0\n", "time must increase strictly"),
        ("0,0,0,0\n0.5,0,0,0\n0.5,0,0,0\n1,0,0,0\n", "time must increase strictly"),
        ("0.5,0,0,0\n1,0,0,0\n", "the recording does not cover the run"),
        ("0,0,0,0\n1,10.0,0,0\n", None),  # exactly the 10 rad/s limit is allowed
        ("0,0,0,0\n1,0,-10.001,0\n", "column 'pitch_rate' exceeds 10"),
        ("# made by hand\n0,0,0,0\n1,0,x,0\n", "line 4 is not numbers"),
        ("0,0,0,0\n1,0,0\n", "line 3 has 3 values, expected 4"),
        ("0,0,0,0\n1,0,nan,0\n", "column 'pitch_rate' has values that are not finite"),
    ],
)
def test_a_recorded_csv_is_checked_at_its_boundaries(tmp_path, body, words):
    path = tmp_path / "hull.csv"
    path.write_text(HEADER + body)
    problems = [p for p in _problems_of(path) if "hull.path" in p]
    if words is None:
        assert problems == []
    else:  # the words open the message or its reason, as written
        assert any(f"hull.path: {words}" in p or f"({words}" in p for p in problems), problems


def _problems_of(path, duration: float = 1.0) -> list[str]:
    try:
        two_axis(f'kind = "recorded"\npath = "{path}"', duration=duration)
    except ScenarioError as exc:
        return exc.problems
    return []


def test_recorded_missing_columns_are_named_but_the_files_header_is_not_quoted(tmp_path):
    """The header is the file's content: a hull path naming another file (/etc/passwd) must not show it."""
    path = tmp_path / "hull.csv"
    path.write_text("# notes\ntime, yaw_rate, secret_word\n0,0,0\n1,0,0\n")
    (problem,) = _problems_of(path)
    expected = "time, yaw_rate, pitch_rate, roll_rate and optionally bounce_velocity"
    assert problem.endswith(f"(missing columns pitch_rate, roll_rate in line 2, the header (expected a header naming "
                            f"{expected}))"), problem  # fmt: skip
    path.write_text(HEADER.replace("\n", ",secret_word\n") + "0,0,0,0,0\n1,0,0,0,0\n")
    (problem,) = _problems_of(path)
    assert "line 1, the header, has an unknown or repeated column" in problem and "secret" not in problem


def test_recorded_files_are_told_apart_even_with_the_same_modification_time(tmp_path):
    """The reading cache is keyed by path and mtime: a second file with the same mtime is not the first."""
    import os

    from turret_stab.disturbance import Recorded

    one, two = tmp_path / "one.csv", tmp_path / "two.csv"
    one.write_text(HEADER + "0,0.01,0,0\n1,0.01,0,0\n")
    two.write_text(HEADER + "0,0.02,0,0\n1,0.02,0,0\n")
    os.utime(two, ns=(os.stat(one).st_atime_ns, os.stat(one).st_mtime_ns))
    assert Recorded(path=str(one)).rate(0.5) == 0.01
    assert Recorded(path=str(two)).rate(0.5) == 0.02
    assert Recorded(path=str(one)).rate(0.5) == 0.01


def test_a_recorded_file_over_50_mib_is_refused_before_it_is_read(tmp_path):
    path = tmp_path / "huge.csv"
    with open(path, "wb") as f:
        f.truncate((50 << 20) + 1)  # sparse: nothing is written
    (problem,) = _problems_of(path)
    assert problem.endswith(f"hull.path: cannot use '{path}' (too large (got {(50 << 20) + 1} bytes, expected at most "
                            "50 MiB))"), problem  # fmt: skip
    with open(path, "wb") as f:
        f.truncate(50 << 20)
    (problem,) = _problems_of(path)
    assert "50 MiB" not in problem and "not a CSV file" in problem  # at the limit it is read


def test_a_relative_recorded_path_is_relative_to_the_scenario_file(tmp_path, monkeypatch):
    """Resolved against the scenario's folder, not the working folder; the command is the CSV
    interpolated linearly."""
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "hull.csv").write_text(HEADER + "0,0.0,0,0\n0.1,0.02,0,0\n")
    text = TWO_AXIS.format(duration=0.05, start=0.0, seed=1) + '[hull]\nkind = "recorded"\npath = "hull.csv"\n'
    (folder / "s.toml").write_text(text)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "hull.csv").write_text(HEADER + "0,0.5,0,0\n0.1,0.5,0,0\n")  # a decoy
    monkeypatch.chdir(elsewhere)
    tr = run(load_scenario(folder / "s.toml")).trace
    np.testing.assert_allclose(tr.hull_rate_command, 0.2 * tr.time, rtol=1e-12, atol=1e-15)


# --- line of sight, torque limits, recording ---------------------------------------------------


def test_line_of_sight_angles_by_hand():
    from turret_stab.metrics import line_of_sight

    ref = np.array([1.0, 0.0, 0.0])
    a, b = 0.003, -0.002  # 3 mrad left, 2 mrad down
    bore = np.array([[math.cos(b) * math.cos(a), math.cos(b) * math.sin(a), math.sin(b)], ref])
    angle, traverse, elevation = line_of_sight(bore, ref)
    assert traverse[0] == pytest.approx(a, rel=1e-12) and elevation[0] == pytest.approx(b, rel=1e-12)
    assert angle[0] == pytest.approx(math.acos(math.cos(a) * math.cos(b)), rel=1e-9)
    assert angle[1] == traverse[1] == elevation[1] == 0.0


def coning(reference: str, elevation0: float = 0.0):
    """Pitch and roll of amplitude A = 0.06 / w rad in quadrature at w = 2 pi rad/s, both axes stabilized on
    ideal bearings, noise-free: (the run, its bore's world azimuth slope over [2, 6] s in rad/s, A^2 w / 2)."""
    w, rate = 2 * np.pi, 0.06
    hull = (f'kind = "prescribed"\npitch_amplitude = [{rate}]\npitch_frequency = [1.0]\nroll_amplitude = [{rate}]\n'
            'roll_frequency = [1.0]\nroll_phase = [1.5707963267948966]')  # fmt: skip
    axis = '[{0}.controller]\n[{0}.friction]\nkind = "paper"\ncoulomb = 0.0\nviscous = 0.0\nstribeck = 0.0\n'
    extra = f'[azimuth]\nreference = "{reference}"\n' + axis.format("azimuth") + axis.format("elevation")
    extra += f"[gun]\nelevation0 = {elevation0}\n"
    result = run(two_axis(hull, duration=6.0, start=2.0, extra=extra))
    tr = result.trace
    v = tr.vehicle
    azimuth = np.unwrap(np.arctan2(v["bore_y"], v["bore_x"]))
    window = tr.time >= 2.0
    slope = np.polyfit(tr.time[window], azimuth[window], 1)[0]
    amplitude = rate / w
    return result, slope, amplitude**2 * w / 2


def test_coning_of_the_hull_drifts_a_turret_referenced_line_of_sight_by_half_omega_a_squared():
    """Coning: a turret held at zero rate about its own (tilted) axis turns in world azimuth at the mean rate
    A^2 w / 2 (psi' ~ theta' phi for small angles), although its axis rate error is tiny: the traverse error
    of a turret-referenced loop on rough ground is geometry, not friction."""
    result, slope, closed_form = coning("turret")
    assert slope == pytest.approx(closed_form, rel=0.1)
    assert result.metrics["axes"]["azimuth"]["rate_rms"] < 0.05 * slope  # the axis itself is held
    assert result.metrics["los"]["traverse_drift_mrad_s"] == pytest.approx(slope * 1e3, rel=0.02)


@pytest.mark.parametrize("elevation0", [0.0, 0.1])
def test_a_gun_referenced_azimuth_loop_holds_the_bore_through_the_same_coning(elevation0):
    """The gun's two bore-normal rates held at zero fix the bore (its rate is w_g x x_g = (0, w_gz, -w_gy) in
    the gun frame): no world-referenced rate is needed, and the coning drift is gone (< 1% of A^2 w / 2)."""
    result, slope, closed_form = coning("gun", elevation0)
    assert abs(slope) < 0.01 * closed_form
    assert abs(result.metrics["los"]["traverse_drift_mrad_s"]) < 0.01 * closed_form * 1e3
    turret = coning("turret", elevation0)[1]
    assert turret > 0.5 * closed_form  # the same hull motion drifts the turret reference (A^2 w / 2 at el = 0)


def test_a_torque_limit_clamps_the_motor_and_the_controller_does_not_wind_up():
    """Elevation limited to 50 N m against a 0.1 m unbalance without equilibrator (196 N m to hold): the
    motor stays at the limit; once the limit is lifted in a second phase the integrator has not wound up,
    so u leaves the limit at once instead of staying saturated while a wound-up state unwinds."""
    from turret_stab.controller import DiscreteController, tustin

    extra = '[gun]\nunbalance = 0.1\nequilibrator = false\n[elevation.controller]\ntorque_limit = 50.0\n' \
            '[elevation.friction]\nkind = "paper"\ncoulomb = 0.0\nviscous = 0.0\nstribeck = 0.0\n'  # fmt: skip
    result = run(two_axis('kind = "prescribed"', duration=0.5, extra=extra))
    u = result.trace.axes["elevation"].control
    assert np.max(np.abs(u)) <= 50.0 + 1e-12 and np.mean(np.abs(u[1000:]) > 49.999) > 0.99
    b, a = tustin((1.509e5, 1.509e5 * 103.6), (1.0, 603.5, 0.0), 1e-4)
    limited, free = DiscreteController(b, a), DiscreteController(b, a)
    for _ in range(2000):  # a constant error that the limited loop cannot null
        y_limited = limited.update_limited(1.0, -50.0, 50.0)
        free.update(1.0)
    assert y_limited == 50.0
    # Clamped, w y = b e + (w - a) y_a with w = (1 - rho z^-1)(1 - p z^-1): the integrator moved to the PI's zero
    # rho, the lag's pole p kept (both by Tustin). At rest y settles at y_a + e b(1) / w(1), as a(1) = 0 (the
    # integrator); z[0] = y - b[0] e. The free state grows without bound.
    rho, p = ((1 - x * 1e-4 / 2) / (1 + x * 1e-4 / 2) for x in (103.6, 603.5))
    assert limited.state[0] == pytest.approx(50.0 + sum(b) / ((1 - rho) * (1 - p)) - b[0], rel=1e-9)
    assert free.state[0] > 10 * abs(limited.state[0])  # the unlimited state ran away
    # The error reversed to -1e-3: rho cancels in b / w, so the excess y - y_a (b(1) / w(1) e) moves from its value
    # for e = 1 to the one for e = -1e-3 with the lag's pole p alone and crosses zero after ln(1000) / -ln(p)
    # samples (114.4): the controller's own lag, not an unwinding integrator.
    after = [limited.update_limited(-1e-3, -50.0, 50.0) for _ in range(400)]
    leaves = next(k for k, y in enumerate(after) if y < 50.0)
    assert leaves == math.floor(math.log(1e3) / -math.log(p))


def test_a_two_axis_recording_has_each_axis_the_line_of_sight_and_the_vehicle(tmp_path):
    from turret_stab import recording

    path = tmp_path / "two.rrd"
    result = run(load_scenario(SCENARIOS / "two_axis_terrain.toml", duration=0.6), recording=path)
    data = recording.load(path)
    tr = result.trace
    for axis in ("azimuth", "elevation"):
        a = tr.axes[axis]
        expected = {
            "rate/v": a.rate, "rate/v_meas": a.rate_measured, "rate/v_d": a.hull_rate, "rate/v_r": a.relative_rate,
            "friction/true": a.friction, "control/u": a.control, "control/u_feedback": a.control_feedback,
            "control/u_compensation": a.control_compensation, "angle/pointing": a.angle,
            "friction/estimate/obs2": a.estimate["obs2"], "rate/v_hat/obs2": a.rate_estimate["obs2"],
        }  # fmt: skip
        for entity, values in expected.items():
            np.testing.assert_array_equal(data[f"{axis}/{entity}"]["values"], values, err_msg=f"{axis}/{entity}")
        assert np.all(data[f"{axis}/friction/coulomb"]["values"] == result.scenario.axis(axis).friction.coulomb)
    v = tr.vehicle
    hull = np.column_stack([tr.axes["azimuth"].hull_rate, v["hull_pitch_rate"], v["hull_roll_rate"]])
    np.testing.assert_array_equal(data["hull/rates"]["values"], hull)
    np.testing.assert_array_equal(data["hull/bounce_velocity"]["values"], v["hull_bounce_velocity"])
    np.testing.assert_array_equal(data["hull/trunnion_accel_z"]["values"], v["trunnion_accel_z"])
    # The line-of-sight error by hand: the bore's azimuth and elevation (the reference is +x, level).
    traverse = np.arctan2(v["bore_y"], v["bore_x"])
    elevation = np.arcsin(v["bore_z"] / np.sqrt(v["bore_x"] ** 2 + v["bore_y"] ** 2 + v["bore_z"] ** 2))
    np.testing.assert_allclose(data["los/error"]["values"], np.column_stack([traverse, elevation]), atol=1e-12)
    counts = recording.row_counts(path)
    for body in ("world/hull", "world/turret", "world/gun", "world/road"):
        assert counts[body]["timed"] > 0, body


def test_recorded_vehicle_rates_interpolate_each_column_and_bounce_is_optional(tmp_path):
    """Columns (bounce, pitch, roll) interpolated linearly by hand; a file without bounce_velocity
    gives zero bounce, and the column is read when present (in any order)."""
    from turret_stab.disturbance import Recorded

    without = tmp_path / "without.csv"
    without.write_text(HEADER + "0,0,0.1,-0.2\n1,0,0.3,0.4\n")
    with_bounce = tmp_path / "with.csv"
    columns = "bounce_velocity, roll_rate, time, pitch_rate, yaw_rate\n"
    with_bounce.write_text(columns + "0.5,-0.2,0,0.1,0\n-0.5,0.4,1,0.3,0\n")
    times = np.array([0.0, 0.25, 1.0])
    expected_pitch, expected_roll = 0.1 + 0.2 * times, -0.2 + 0.6 * times
    np.testing.assert_allclose(Recorded(path=str(without)).vehicle_rates(times),
                               np.column_stack([0 * times, expected_pitch, expected_roll]), rtol=1e-15)  # fmt: skip
    np.testing.assert_allclose(Recorded(path=str(with_bounce)).vehicle_rates(times),
                               np.column_stack([0.5 - times, expected_pitch, expected_roll]), rtol=1e-15)  # fmt: skip


def test_the_secant_keeps_the_gun_referenced_loop_gain_at_any_elevation_of_either_sign():
    """Steering yaw at 5 Hz through a viscous ring bearing (b = 2000 N m s/rad). At elevation el the bore's
    traverse axis is tilted by el from the azimuth axis: the bearing's torque reaches it as cos(el) b v_r,
    and the motor's as cos(el) u. With the secant (u = J C(e) / cos(el)) the loop gain is J C whatever el,
    so the bore's traverse rate is about cos(el) b v_hull / (J(el) C(j w)), J(el) the azimuth inertia at
    that elevation (MuJoCo's mass matrix): relative to el = 0 the ratio cos(el) J(0) / J(el), 0.911 at
    +-0.5 rad. Without the secant the gain would fall by cos(el) too and the ratio be J(0) / J(el) = 1.04."""
    hull = 'kind = "prescribed"\nyaw_amplitude = [0.05]\nyaw_frequency = [5.0]'
    viscous = '[azimuth.controller]\n[azimuth.friction]\nkind = "paper"\ncoulomb = 0.0\nviscous = 2000.0\n' \
              'stribeck = 0.0\n[elevation.controller]\n'  # fmt: skip

    def loop(elevation0: float, reference: str = "gun") -> tuple[float, float]:
        extra = f'[azimuth]\nreference = "{reference}"\n{viscous}[gun]\nelevation0 = {elevation0}\n'
        s = two_axis(hull, duration=1.0, start=0.4, extra=extra)
        return run(s).metrics["axes"]["azimuth"]["rate_rms"], load_model(s).axis("azimuth").inertia

    level, inertia0 = loop(0.0)
    assert 1e-4 < level / (0.05 / math.sqrt(2)) < 0.1  # rejected, not absent
    assert loop(0.0, "turret")[0] == pytest.approx(level, rel=1e-6)  # at el = 0 the two references coincide
    for elevation0 in (-0.5, 0.5):
        rate, inertia = loop(elevation0)
        assert inertia < 0.97 * inertia0  # the elevated gun's inertia about the azimuth axis is smaller
        assert rate / level == pytest.approx(math.cos(elevation0) * inertia0 / inertia, rel=0.01), elevation0


@pytest.mark.parametrize("elevation0", [0.0, 0.1, 0.3])
def test_a_passive_turret_picks_up_the_roll_rate_in_proportion_to_the_mass_coupling_at_its_elevation(elevation0):
    """The ideal, unpowered turret keeps M_az . qdot = 0: its rate is -M[az, roll] / M[az, az] of the roll
    rate. By hand from the MJCF: the turret's and the gun's centres of mass give -m x z = 14000 x 0.142857 x
    1.1 - 2000 x 1.0 x 1.15 = -100 kg m^2, and the elevated gun's inertia (Izz - Ixx = 3320 kg m^2) adds
    -3320 sin(el) cos(el), while M[az, az] = 20,686 - 3320 sin(el)^2: 0.48% at el = 0, 2.1% at 0.1 rad and
    5.1% at 0.3 rad (the README's 0.48% holds only level)."""
    el = elevation0
    coupling = -(100.0 + 3320.0 * math.sin(el) * math.cos(el))
    inertia = 20_686.0 - 3320.0 * math.sin(el) ** 2
    hull = 'kind = "prescribed"\nroll_amplitude = [0.06]\nroll_frequency = [1.3]'
    s = two_axis(hull, extra=f"[gun]\nelevation0 = {el}\n").replace_axis("azimuth", reference="turret")
    tm = load_model(s)
    m = tm.mass_matrix()
    az, roll = tm.axis("azimuth").dof, tm.vehicle_dofs[2]
    assert m[az, roll] == pytest.approx(coupling, rel=1e-3) and m[az, az] == pytest.approx(inertia, rel=1e-4)
    tr = run(s).trace
    leak = -coupling / inertia * tr.vehicle["hull_roll_rate"]
    assert np.max(np.abs(tr.axes["azimuth"].rate - leak)) < 0.02 * np.max(np.abs(leak))


def test_the_road_kernels_segment_search_is_searchsorted_from_any_start_in_either_direction():
    """kernels._segment (the road kernel's segment of a point, followed from the previous point's) against
    np.searchsorted on the grid, clipped: points before and beyond the grid, on its points, moving forward and
    back, and from a stale segment."""
    from turret_stab import kernels

    grid = -1.3 + 0.05 * np.arange(-3, 200)
    last = len(grid) - 2
    rng = np.random.default_rng(5)
    points = np.concatenate([grid[::7], grid[::-5], rng.uniform(-3.0, 12.0, 300), [grid[0], grid[-1], -50.0, 50.0]])
    want = np.clip(np.searchsorted(grid, points, side="right") - 1, 0, last)
    q = -1
    for x, expected in zip(points.tolist(), want.tolist(), strict=True):
        q = kernels._segment(grid, last, x, q)
        assert q == expected, x
        assert kernels._segment(grid, last, x, -1) == expected, x  # (from no previous point: the bisection)
        assert kernels._segment(grid, last, x, int(rng.integers(0, last + 1))) == expected, x


@pytest.mark.parametrize("contact_length", [0.0, 1.0])
def test_the_compiled_road_forces_are_the_numpy_ones_to_the_bit_and_the_interpolation_they_document(contact_length):
    """A class E road, 1 s of steps: the compiled kernel's station forces equal RoadInput.at's to the bit (the
    backends share a run's road), and both are k (u + L0) + c du with u np.interp's linear interpolation (the
    moving average its trapezoids between the grid points, for a contact) and du its rate, within 1e-9 relative."""
    pytest.importorskip("numba")
    from turret_stab.jitcache import load

    s = two_axis('kind = "terrain"\nroad_class = "E"\nspeed = 10.0', duration=3.0,
                 extra=f"[vehicle]\ncontact_length = {contact_length}\n")  # fmt: skip
    r = RoadInput(s, s.vehicle)
    times = 0.5 + np.arange(10001) * 1e-4
    width = len(r.stations)
    preload = np.linspace(0.01, 0.02, width)
    numpy_forces, compiled_forces = np.zeros(len(times) * width), np.full(len(times) * width, np.nan)
    r.forces(times, 1e5, 5e3, preload, numpy_forces)
    r.forces(times, 1e5, 5e3, preload, compiled_forces, load()[0].road_forces)
    assert np.array_equal(numpy_forces, compiled_forces)
    forces = numpy_forces.reshape(len(times), width)
    for j, (name, x, _) in enumerate(r.stations[:3]):
        h = r.heights[name[8]]
        for i in (0, 3777, 10000):
            st = r.speed * times[i] + x
            if contact_length:
                half = 0.5 * contact_length
                z = np.concatenate([[st - half], r.grid[(r.grid > st - half) & (r.grid < st + half)], [st + half]])
                u = np.trapezoid(np.interp(z, r.grid, h), z) / contact_length  # exact: the profile is linear between
                du = r.speed * (np.interp(st + half, r.grid, h) - np.interp(st - half, r.grid, h)) / contact_length
            else:
                q = int(np.searchsorted(r.grid, st, "right")) - 1  # the segment from the last grid point at or before
                u, du = np.interp(st, r.grid, h), r.speed * (h[q + 1] - h[q]) / (r.grid[q + 1] - r.grid[q])
            assert forces[i, j] == pytest.approx(1e5 * (u + preload[j]) + 5e3 * du, rel=1e-9), (name, i)


def test_a_vehicle_built_in_python_with_whole_number_stations_runs_compiled_as_with_floats():
    """``VehicleSpec`` station_x as ints (numbers: validation takes them, and TOML's parser makes them floats but
    Python does not) on the compiled backend: the road's compiled kernel, of a float64 signature, is given the
    stations as float64, so the run is the floats' run to the bit (it raised TypeError "No matching definition")."""
    pytest.importorskip("numba")
    import dataclasses

    from turret_stab.jitcache import load

    load()  # (loaded before the run: the road's forces are then the compiled kernel's from its first block)
    s = load_scenario("two_axis_terrain", {"sim.backend": "compiled"}, duration=0.05)
    traces = [run(dataclasses.replace(s, vehicle=dataclasses.replace(s.vehicle, station_x=xs))).trace
              for xs in ((2, 1, -1, -2), (2.0, 1.0, -1.0, -2.0))]  # fmt: skip
    assert len(traces[0]) == len(traces[1]) > 0
    for (name, whole), (_, floats) in zip(traces[0].columns(), traces[1].columns(), strict=True):
        assert np.array_equal(whole, floats, equal_nan=True), name


@pytest.mark.parametrize("edit", ["body_mass", "body_pos", "body_quat", "jnt_pos", "gravity_off"])
def test_the_static_preload_follows_a_users_edit_of_the_model_between_calls(edit):
    """The rest pose's gravity forces are cached with M: after a user edits the model (a body's mass, where the
    turret sits on the hull, a joint's position, gravity switched off), the preload is again the one solved from
    a fresh MjData's mj_forward at the rest pose, to the bit."""
    from turret_stab.vehicle import static_preload

    tm, vehicle = load_model(two_axis('kind = "terrain"')), VehicleSpec()

    def fresh() -> np.ndarray:
        d = mujoco.MjData(tm.model)
        mujoco.mj_forward(tm.model, d)  # (the rest pose: this model's initial positions are its qpos0)
        jac = np.array([[1.0, -x, y] for _, x, y in vehicle.stations()])
        gravity = d.qfrc_bias[list(tm.vehicle_dofs)]
        return jac @ np.linalg.lstsq(vehicle.spring * (jac.T @ jac), gravity, rcond=None)[0]

    assert not tm.initial_qpos
    assert static_preload(tm, vehicle).tobytes() == fresh().tobytes()
    m, body = tm.model, tm.model.nbody - 1
    if edit == "body_mass":
        m.body_mass[body] *= 1.3
    elif edit == "gravity_off":
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
    else:
        getattr(m, edit)[-1] += 0.05
    assert static_preload(tm, vehicle).tobytes() == fresh().tobytes()
