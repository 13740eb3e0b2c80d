"""Rerun recordings: written headless during the run, read back with rerun's own reader."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import SCENARIOS, scenario
from rerun.chunk import RrdReader

from turret_stab import recording, run
from turret_stab.cli import main

ENTITIES = [
    "rate/v", "rate/v_meas", "rate/v_d", "rate/v_r", "rate/v_hat/obs2", "friction/true", "friction/coulomb",
    "friction/estimate/obs1", "friction/estimate/obs2", "control/u", "control/u_feedback",
    "control/u_compensation", "angle/pointing",
]  # fmt: skip


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "recording.rrd"
    result = run(scenario("paper_fig5", duration=1.5, metrics_start=0.5), recording=path)
    return result, path


def test_every_entity_reads_back_with_one_row_per_trace_sample(recorded):
    result, path = recorded
    data = recording.load(path)
    assert set(ENTITIES) <= set(data)
    for entity in ENTITIES:
        assert len(data[entity]["time"]) == len(result.trace), entity
        np.testing.assert_allclose(data[entity]["time"], result.trace.time, atol=1e-9, rtol=0)
    tr = result.trace
    expected = {
        "rate/v": tr.rate, "rate/v_meas": tr.rate_measured, "rate/v_r": tr.relative_rate,
        "rate/v_hat/obs2": tr.rate_estimate["obs2"], "friction/true": tr.friction,
        "friction/estimate/obs1": tr.estimate["obs1"], "friction/estimate/obs2": tr.estimate["obs2"],
        "control/u": tr.control, "control/u_feedback": tr.control_feedback,
        "control/u_compensation": tr.control_compensation, "angle/pointing": tr.angle,
    }  # fmt: skip
    for entity, values in expected.items():
        np.testing.assert_array_equal(data[entity]["values"], values, err_msg=entity)
    both = data["rate/v_d"]["values"]
    assert both.shape == (len(result.trace), 2)
    np.testing.assert_array_equal(both[:, 0], result.trace.hull_rate_command)
    np.testing.assert_array_equal(both[:, 1], result.trace.hull_rate)
    assert np.all(data["friction/coulomb"]["values"] == 0.05)


def test_reduced_order_observer_has_no_rate_entity(recorded):
    assert "rate/v_hat/obs1" not in recording.load(recorded[1])


def test_3d_bodies_text_documents_and_properties_are_stored(recorded):
    result, path = recorded
    counts = recording.row_counts(path)
    frames = math.ceil(len(result.trace) / round(1 / (60 * result.scenario.sim.period)))
    assert counts["world/hull"]["timed"] == frames
    assert counts["world/hull/turret"]["timed"] == frames
    for geom in ("world/hull/hull_body", "world/hull/turret/turret_body", "world/hull/turret/barrel"):
        assert counts[geom]["static"] >= 1
    assert counts["scenario"]["static"] == 1 and counts["metrics"]["static"] == 1
    assert counts["__properties/scenario"]["static"] == 1
    assert _property(path, "/__properties/backend", "name") == [[result.metrics["backend"]]]
    assert counts["rate/v"]["static"] == 1  # the series style, logged once


def _property(path, entity: str, column: str) -> list:
    """The values of a recording property's column, read with rerun's reader."""
    reader = RrdReader(str(path))
    values = []
    for store in reader.recordings():
        for chunk in reader.stream(store=store).to_chunks():
            if str(chunk.entity_path) == entity:
                values += chunk.to_record_batch().column(column).to_pylist()
    return values


def test_blueprint_is_stored_in_the_file_with_the_paper_tabs(recorded):
    reader = RrdReader(str(recorded[1]))
    stores = reader.blueprints()
    assert stores
    names = []
    for chunk in reader.stream(store=stores[0]).to_chunks():
        batch = chunk.to_record_batch()
        for column in ("ContainerBlueprint:display_name", "ViewBlueprint:display_name"):
            if column in batch.schema.names:
                names += [str(x) for x in batch.column(column).to_pylist()]
    for tab in ("Fig. 3: rates", "Fig. 4: friction estimates", "Fig. 5: compensation", "3D", "Scenario"):
        assert any(tab in n for n in names), (tab, names)


def test_recording_does_not_change_the_run(recorded):
    result, _ = recorded
    plain = run(result.scenario)
    assert plain.metrics == result.metrics


def test_cli_writes_recording_by_default_and_skips_it_on_request(tmp_path, capsys):
    path = tmp_path / "s.toml"
    text = (SCENARIOS / "paper_fig3.toml").read_text()
    path.write_text(
        text.replace("duration = 10.0", "duration = 0.5").replace("metrics_start = 2.0", "metrics_start = 0.1")
    )
    assert main(["run", str(path), "--out", str(tmp_path / "a")]) == 0
    assert (tmp_path / "a" / "recording.rrd").stat().st_size > 0
    assert (tmp_path / "a" / "summary.png").exists()
    assert main(["run", str(path), "--out", str(tmp_path / "b"), "--no-recording"]) == 0
    assert not (tmp_path / "b" / "recording.rrd").exists()
    assert "rerun " in capsys.readouterr().out


def test_failed_run_leaves_no_recording(tmp_path):

    class Failing:
        coulomb_level = 0.05

        def torque(self, relative_rate: float) -> float:
            raise RuntimeError("boom")

    path = tmp_path / "r.rrd"
    s = scenario("paper_fig3", duration=0.5, metrics_start=0.0).replace_axis(friction=Failing())
    with pytest.raises(RuntimeError, match="boom"):
        run(s, recording=path)
    assert not path.exists()


def test_record_every_n_keeps_every_nth_sample_across_blocks(tmp_path):
    path = tmp_path / "every.rrd"
    result = run(scenario("paper_fig5", duration=2.3, metrics_start=0.5), recording=path, record_every=7)
    data = recording.load(path)
    np.testing.assert_array_equal(data["rate/v"]["values"], result.trace.rate[::7])
    np.testing.assert_allclose(data["rate/v"]["time"], result.trace.time[::7], atol=1e-9, rtol=0)
    counts = recording.row_counts(path)
    assert counts["world/hull"]["timed"] == math.ceil(len(result.trace) / round(1 / (60 * 1e-4)))


def test_a_last_block_of_one_sample_is_recorded(tmp_path):
    path = tmp_path / "one.rrd"
    result = run(scenario("paper_fig5", duration=1.0001, metrics_start=0.5), recording=path)
    assert len(result.trace) % 10_000 == 1  # blocks of 10,000 samples: the last one holds one
    data = recording.load(path)
    np.testing.assert_array_equal(data["rate/v"]["values"], result.trace.rate)


def test_drawn_geometry_has_the_sizes_and_places_of_the_mjcf_geoms(recorded):
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(SCENARIOS.parent / "mjcf" / "turret_azimuth.xml"))
    drawn = {}
    for chunk in RrdReader(str(recorded[1])).stream().to_chunks():
        if chunk.is_static and str(chunk.entity_path).startswith("/world/"):
            batch = chunk.to_record_batch()
            drawn[str(chunk.entity_path).rsplit("/", 1)[1]] = {n.split(":")[-1]: batch.column(n).to_pylist()[0][0]
                                                               for n in batch.schema.names if ":" in n}  # fmt: skip
    for name in ("hull_body", "track_left", "turret_body", "mantlet", "turret_ring", "barrel"):
        geom = model.geom(name)
        if geom.type[0] == mujoco.mjtGeom.mjGEOM_BOX:
            np.testing.assert_allclose(drawn[name]["half_sizes"], geom.size, rtol=1e-6, err_msg=name)
        else:  # a cylinder: MuJoCo's size is (radius, half-length)
            assert drawn[name]["radii"] == pytest.approx(geom.size[0], rel=1e-6), name
            assert drawn[name]["lengths"] == pytest.approx(2 * geom.size[1], rel=1e-6), name
        np.testing.assert_allclose(drawn[name]["centers"], geom.pos, rtol=1e-6, atol=1e-7, err_msg=name)
    assert drawn["barrel"]["lengths"] == pytest.approx(4.0)  # fromto="1.4 0 0.35 5.4 0 0.35"


def test_the_pose_quaternion_product_is_mujocos():
    """``_quat_mul`` (x, y, z, w) against ``mju_mulQuat`` (w, x, y, z) on random unit quaternions: the
    drawn bodies' orientation is body frame times joint rotation, and a user's MJCF may rotate a body."""
    import mujoco

    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(2, 20, 4))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    product = recording._quat_mul(a, b)
    for qa, qb, got in zip(a, b, product, strict=True):
        expected = np.zeros(4)
        mujoco.mju_mulQuat(expected, np.roll(qa, 1), np.roll(qb, 1))  # to (w, x, y, z)
        np.testing.assert_allclose(np.roll(got, 1), expected, rtol=0, atol=1e-15)
