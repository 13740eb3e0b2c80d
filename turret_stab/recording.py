"""Rerun recordings (.rrd) of a run, written headless, and reading them back.

Open one later with ``rerun DIR/recording.rrd``; the blueprint stored in the file lays out one
tab per paper figure, a 3D view and the scenario text. All time series are on the ``sim_time``
(duration) timeline, one row per control sample; the 3D body transforms are decimated to about
60 frames per simulated second.

Entities (SI units):

========================== ======================================================================
``rate/v``                 absolute turret rate v, rad/s
``rate/v_meas``            measured rate v_m (Eq. 24), rad/s
``rate/v_d``               hull rate, two series: commanded, actual; rad/s
``rate/v_r``               relative rate v_r across the bearing, rad/s
``rate/v_hat/<observer>``  rate estimate of each observer that has one (Theorem 2), rad/s
``friction/true``          applied friction torque Fr(v_r), N m
``friction/coulomb``       true Coulomb level f_r, N m
``friction/estimate/<o>``  Coulomb estimate f_hat of each observer, N m
``control/u``              total motor torque, N m
``control/u_feedback``     feedback torque u_f from C(s), N m
``control/u_compensation`` compensation f_hat s(v_r) (Eq. 19), N m
``angle/pointing``         absolute turret azimuth (integral of v), rad
``world/...``              hull, turret and barrel geometry with ``Transform3D`` over time
``scenario``, ``metrics``  the scenario TOML and the metrics JSON (``TextDocument``, static)
========================== ======================================================================

Recording properties ``scenario`` hold the scenario name and seed, ``backend`` the loop's backend.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from .model import TurretModel
from .scenario import Scenario
from .trace import Trace

TIMELINE = "sim_time"
FRAMES_PER_SECOND = 60.0

_BLUE, _ORANGE, _GREEN, _RED, _GREY, _PURPLE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (127, 127, 127),
    (148, 103, 189),
)
_OBSERVER_COLORS = [(148, 103, 189), (23, 190, 207), (188, 189, 34), (227, 119, 194), (140, 86, 75)]


def _prefix(scenario: Scenario, axis) -> str:
    """Entity prefix of an axis: none for the paper's one-axis turret, ``<axis>/`` on the two-axis vehicle."""
    return "" if len(scenario.axes) == 1 else f"{axis.name}/"


def series_styles(scenario: Scenario) -> dict[str, tuple[list[str], list[tuple[int, int, int]]]]:
    """Time-series entities of a run: path -> (series names, colors)."""
    out = {}
    for axis in scenario.axes:
        p = _prefix(scenario, axis)
        comp = "f_hat s(v_r)"
        if axis.compensation.observer and type(axis.observer(axis.compensation.observer)).estimates != "coulomb":
            comp = "d_hat"
        out.update({
            f"{p}rate/v": (["v"], [_BLUE]),
            f"{p}rate/v_meas": (["v_m"], [_GREY]),
            f"{p}rate/v_d": (["v_d commanded", "v_d actual"] if not p else ["v_d"], [_ORANGE, _RED] if not p else
                             [_RED]),
            f"{p}rate/v_r": (["v_r"], [_GREEN]),
            f"{p}friction/true": (["Fr(v_r)"], [_GREY]),
            f"{p}friction/coulomb": (["f_r true"], [(0, 0, 0)]),
            f"{p}control/u": (["u"], [_BLUE]),
            f"{p}control/u_feedback": (["u_f"], [_ORANGE]),
            f"{p}control/u_compensation": ([comp], [_GREEN]),
            f"{p}angle/pointing": (["turret azimuth" if not p else f"{axis.name} angle"], [_PURPLE]),
        })  # fmt: skip
        for i, spec in enumerate(axis.observers):
            color = _OBSERVER_COLORS[i % len(_OBSERVER_COLORS)]
            out[f"{p}friction/estimate/{spec.name}"] = ([f"f_hat {spec.name}"], [color])
            if type(spec).provides_rate:
                out[f"{p}rate/v_hat/{spec.name}"] = ([f"v_hat {spec.name}"], [color])
    if len(scenario.axes) > 1:
        out["los/error"] = (["traverse", "elevation"], [_BLUE, _RED])
        out["hull/rates"] = (["yaw", "pitch", "roll"], [_ORANGE, _GREEN, _PURPLE])
        out["hull/bounce_velocity"] = (["bounce velocity"], [_GREY])
        out["hull/trunnion_accel_z"] = (["trunnion a_z (specific force)"], [_RED])
    return out


def series_values(tr: Trace, scenario: Scenario) -> dict[str, np.ndarray]:
    """Values of every entity of :func:`series_styles` for the rows of ``tr``: (n,) or (n, k)."""
    out = {}
    for axis in scenario.axes:
        p = _prefix(scenario, axis)
        a = tr.axes[axis.name]
        coulomb = axis.friction.coulomb_level if axis.friction is not None else 0.0
        out.update({
            f"{p}rate/v": a.rate,
            f"{p}rate/v_meas": a.rate_measured,
            f"{p}rate/v_d": np.column_stack([tr.hull_rate_command, a.hull_rate]) if not p else a.hull_rate,
            f"{p}rate/v_r": a.relative_rate,
            f"{p}friction/true": a.friction,
            f"{p}friction/coulomb": np.full(len(tr), coulomb),
            f"{p}control/u": a.control,
            f"{p}control/u_feedback": a.control_feedback,
            f"{p}control/u_compensation": a.control_compensation,
            f"{p}angle/pointing": a.angle,
        })  # fmt: skip
        for spec in axis.observers:
            out[f"{p}friction/estimate/{spec.name}"] = a.estimate[spec.name]
            if type(spec).provides_rate:
                out[f"{p}rate/v_hat/{spec.name}"] = a.rate_estimate[spec.name]
    if len(scenario.axes) > 1:
        from .metrics import line_of_sight

        v = tr.vehicle
        bore = np.column_stack([v["bore_x"], v["bore_y"], v["bore_z"]])
        _, traverse, elevation = line_of_sight(bore, np.array([1.0, 0.0, 0.0]))
        out["los/error"] = np.column_stack([traverse, elevation])
        first = tr.axes[scenario.axes[0].name]
        out["hull/rates"] = np.column_stack([first.hull_rate, v["hull_pitch_rate"], v["hull_roll_rate"]])
        out["hull/bounce_velocity"] = v["hull_bounce_velocity"]
        out["hull/trunnion_accel_z"] = v["trunnion_accel_z"]
    return out


def blueprint(scenario: Scenario | None = None) -> rrb.Blueprint:
    """One-axis tabs: Fig. 3 (rates), Fig. 4 (estimates), Fig. 5 (compensated rate, v_hat), control, 3D,
    text. Two-axis tabs: one per axis, the line of sight and the hull, 3D, text."""
    ts = rrb.TimeSeriesView
    if scenario is not None and len(scenario.axes) > 1:
        tabs = [
            rrb.Vertical(
                ts(name=f"{a.name}: inertial rate v and v_hat (rad/s)", origin=a.name,
                   contents=[f"{a.name}/rate/v", f"{a.name}/rate/v_hat/**"]),
                ts(name=f"{a.name}: base and relative rate (rad/s)", origin=a.name,
                   contents=[f"{a.name}/rate/v_d", f"{a.name}/rate/v_r"]),
                ts(name=f"{a.name}: torques (N m)", origin=f"{a.name}/control"),
                ts(name=f"{a.name}: friction and estimates (N m)", origin=f"{a.name}/friction"),
                name=a.name.capitalize(),
            )
            for a in scenario.axes
        ]  # fmt: skip
        tabs.append(
            rrb.Vertical(
                ts(name="Line-of-sight error: traverse, elevation (rad)", origin="los"),
                ts(name="Hull rates: yaw, pitch, roll (rad/s)", origin="hull", contents=["hull/rates"]),
                ts(name="Trunnion accelerometer z (m/s^2)", origin="hull", contents=["hull/trunnion_accel_z"]),
                name="Line of sight",
            )
        )
        return rrb.Blueprint(
            rrb.Tabs(
                *tabs,
                rrb.Spatial3DView(name="3D", origin="world"),
                rrb.Horizontal(
                    rrb.TextDocumentView(name="Scenario", origin="scenario"),
                    rrb.TextDocumentView(name="Metrics", origin="metrics"),
                    name="Scenario and metrics",
                ),
            )
        )
    return rrb.Blueprint(
        rrb.Tabs(
            rrb.Vertical(
                ts(name="Turret rate v (rad/s)", origin="rate", contents=["rate/v"]),
                ts(name="Hull and relative rate (rad/s)", origin="rate", contents=["rate/v_d", "rate/v_r"]),
                name="Fig. 3: rates",
            ),
            rrb.Vertical(
                ts(
                    name="Coulomb estimates vs true f_r (N m)",
                    origin="friction",
                    contents=["friction/estimate/**", "friction/coulomb"],
                ),
                ts(name="Applied friction (N m)", origin="friction", contents=["friction/true"]),
                name="Fig. 4: friction estimates",
            ),
            rrb.Vertical(
                ts(name="Turret rate v (rad/s)", origin="rate", contents=["rate/v"]),
                ts(
                    name="Measured v_m and filtered v_hat (rad/s)",
                    origin="rate",
                    contents=["rate/v_meas", "rate/v_hat/**"],
                ),
                name="Fig. 5: compensation",
            ),
            rrb.Vertical(
                ts(name="Control torque (N m)", origin="control"),
                ts(name="Pointing angle (rad)", origin="angle"),
                name="Control and pointing",
            ),
            rrb.Spatial3DView(name="3D", origin="world"),
            rrb.Horizontal(
                rrb.TextDocumentView(name="Scenario", origin="scenario"),
                rrb.TextDocumentView(name="Metrics", origin="metrics"),
                name="Scenario and metrics",
            ),
        )
    )


_SCALARS_METADATA = {
    b"rerun:archetype": b"rerun.archetypes.Scalars",
    b"rerun:component": b"Scalars:scalars",
    b"rerun:component_type": b"rerun.components.Scalar",
    b"rerun:kind": b"data",
}


def _scalars_metadata(entity: str) -> dict[bytes, bytes]:
    return {**_SCALARS_METADATA, b"rerun:entity_path": f"/{entity}".encode()}


@functools.lru_cache(maxsize=16)
def _offsets(rows: int, width: int) -> pa.Array:
    return pa.array(np.arange(0, rows * width + 1, width, dtype=np.int32))


def _scalars_array(values: np.ndarray) -> pa.ListArray:
    """``Scalars:scalars`` column: one list of 1 (or k, for an (n, k) array) float64 per row.

    The values are copied: rerun encodes asynchronously, and the loop reuses its block arrays.
    """
    values = np.array(values, dtype=np.float64, copy=True, order="C")
    width = 1 if values.ndim == 1 else values.shape[1]
    return pa.ListArray.from_arrays(_offsets(len(values), width), pa.array(values.ravel()))


def _nanoseconds(seconds: np.ndarray) -> np.ndarray:
    """Times in s as ``timedelta64[ns]`` (rerun's native duration; converted once per block)."""
    return np.rint(seconds * 1e9).astype(np.int64).astype("timedelta64[ns]")


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (x, y, z, w), broadcasting over rows."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


BODY_PATHS = {
    "one_axis": {"world": "world", "hull": "world/hull", "turret": "world/hull/turret"},
    "two_axis": {"world": "world", "hull": "world/hull", "turret": "world/turret", "gun": "world/gun"},
}
"""Entity of each drawn body: the one-axis turret nested in its hull (relative transforms); the two-axis
vehicle's bodies side by side, each with its world pose from MuJoCo's kinematics."""


def _log_geometry(rec: rr.RecordingStream, tm: TurretModel) -> dict[str, str]:
    """Static geoms under their bodies' entities; returns body name -> entity path."""
    paths = BODY_PATHS[tm.layout.name]
    for g in tm.visual_geoms():
        if g.body not in paths:
            continue
        entity = f"{paths[g.body]}/{g.name}"
        color = [round(255 * c) for c in g.rgba]
        if g.kind == "box":
            rec.log(
                entity,
                rr.Boxes3D(
                    half_sizes=[g.size], centers=[g.pos], quaternions=[g.quat_xyzw], colors=[color], fill_mode="solid"
                ),
                static=True,
            )
        elif g.kind == "cylinder":
            rec.log(
                entity,
                rr.Cylinders3D(
                    lengths=[2 * g.size[1]],
                    radii=[g.size[0]],
                    centers=[g.pos],
                    quaternions=[g.quat_xyzw],
                    colors=[color],
                    fill_mode="solid",
                ),
                static=True,
            )
        elif g.kind == "plane":
            rec.log(
                entity,
                rr.Boxes3D(
                    half_sizes=[(g.size[0], g.size[1], 0.005)],
                    centers=[g.pos],
                    colors=[[90, 95, 95, 255]],
                    fill_mode="solid",
                ),
                static=True,
            )
    return paths


class Recorder:
    """Writes one run's recording while it runs: static parts on open, trace rows as they come.

    Used as a sample sink of :meth:`turret_stab.loop.ClosedLoop.run` (``append`` is called with each
    finished range of trace rows), so rerun encodes and writes on its own threads while the
    simulation goes on. :meth:`finish` adds the metrics and closes the file; only a closed file
    is complete.
    """

    def __init__(
        self,
        path: str | Path,
        scenario: Scenario,
        turret: TurretModel | None = None,
        every: int = 1,
        backend: str | None = None,
    ) -> None:
        if every < 1:
            raise ValueError(f"record every must be >= 1 (got {every})")
        self.path = Path(path)
        self.scenario = scenario
        self.every = every
        if turret is None:
            from .scenario import load_model

            turret = load_model(scenario)
        self.turret = turret
        self.two_axis = turret.layout.name == "two_axis"
        self._frame_step = max(1, round(1.0 / (FRAMES_PER_SECOND * scenario.sim.period)))
        self._styles = series_styles(scenario)
        self._frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.rec = rec = rr.RecordingStream("turret_stab", recording_id=f"{scenario.name}-seed{scenario.seed}")
        rec.set_sinks(rr.FileSink(str(self.path)))
        rec.send_blueprint(blueprint(scenario))
        rec.send_recording_name(scenario.name)
        rec.send_property("scenario", rr.AnyValues(name=scenario.name, seed=scenario.seed))
        if backend is not None:
            rec.send_property("backend", rr.AnyValues(name=backend))
        for entity, (names, colors) in self._styles.items():
            rec.log(entity, rr.SeriesLines(names=names, colors=colors, widths=[1.5] * len(names)), static=True)
        _log_geometry(rec, self.turret)
        if self.two_axis and getattr(scenario.hull, "kind", "") == "terrain":
            self._log_road()
        rec.log("scenario", rr.TextDocument(scenario.text or scenario.name, media_type="text/plain"), static=True)

    def append(self, block: Trace, start: int = 0) -> None:
        """Log a block of samples (first = sample ``start``): the series at every ``every``-th sample
        (all of them by default), body poses at ~60 fps."""
        if len(block) == 0:
            return
        frames = block
        if self.every > 1:
            first = -(-start // self.every) * self.every - start
            block = block.view(slice(first, None, self.every))
        # All series of the block go out as one Arrow record batch (one call; rerun splits it into
        # one chunk per entity in its own threads): about 3x less work here than send_columns per entity.
        arrays = [pa.array(_nanoseconds(block.time))]
        fields = [pa.field(TIMELINE, pa.duration("ns"))]
        for entity, values in series_values(block, self.scenario).items():
            arrays.append(_scalars_array(values))
            fields.append(pa.field(f"/{entity}:Scalars:scalars", arrays[-1].type, metadata=_scalars_metadata(entity)))
        rr.send_record_batch(pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields)), self.rec, index=TIMELINE)
        # Body poses at ~60 frames per simulated second, kept (small) and sent at the end.
        first = -(-start // self._frame_step) * self._frame_step - start
        idx = np.arange(first, len(frames), self._frame_step)
        if self.two_axis:
            v = frames.vehicle
            joints = ("hull_bounce", "hull_pitch", "hull_roll", "azimuth_joint", "elevation_joint")
            self._frames.append((frames.time[idx].copy(), frames.hull_angle[idx].copy(),
                                 np.column_stack([v[j][idx] for j in joints])))  # fmt: skip
            return
        self._frames.append((frames.time[idx].copy(), frames.hull_angle[idx].copy(), frames.angle[idx].copy()))

    def _log_road(self) -> None:
        """Both tracks' road profiles as static lines; the road entity moves back at the vehicle's speed."""
        from .vehicle import RoadInput, VehicleSpec

        vehicle = self.scenario.vehicle or VehicleSpec()
        road = RoadInput(self.scenario, vehicle)
        every = max(1, round(0.2 / road.SPACING))
        s = road.grid[::every]
        strips = [
            np.column_stack([s, np.full_like(s, y), road.heights[side][::every]])
            for side, y in (("l", vehicle.track_half_width), ("r", -vehicle.track_half_width))
        ]
        self.rec.log("world/road", rr.LineStrips3D(strips, colors=[[140, 120, 90]], radii=0.03), static=True)
        self._road_speed = road.speed

    def _send_vehicle_frames(self, time: np.ndarray, hull_angle: np.ndarray, joints: np.ndarray) -> None:
        """World poses of hull, turret and gun per frame, from MuJoCo's kinematics of the recorded joints."""
        import mujoco

        m = self.turret.model
        d = mujoco.MjData(m)
        tm = self.turret
        qpos = [tm.hull_qpos, *tm.vehicle_qpos, tm.axis("azimuth").qpos, tm.axis("elevation").qpos]
        bodies = {name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name) for name in ("hull", "turret", "gun")}
        pos = {name: np.empty((len(time), 3)) for name in bodies}
        quat = {name: np.empty((len(time), 4)) for name in bodies}
        for i in range(len(time)):
            d.qpos[qpos] = [hull_angle[i], *joints[i]]
            mujoco.mj_kinematics(m, d)  # positions only: calls no callback
            for name, b in bodies.items():
                pos[name][i] = d.xpos[b]
                w, x, y, z = d.xquat[b]
                quat[name][i] = (x, y, z, w)
        frame_time = rr.TimeColumn(TIMELINE, duration=_nanoseconds(time))
        for name in bodies:
            columns = rr.Transform3D.columns(translation=pos[name], quaternion=quat[name])
            rr.send_columns(f"world/{name}", indexes=[frame_time], columns=columns, recording=self.rec)
        if hasattr(self, "_road_speed"):
            shift = np.column_stack([-self._road_speed * time, np.zeros_like(time), np.zeros_like(time)])
            rr.send_columns("world/road", indexes=[frame_time], columns=rr.Transform3D.columns(translation=shift),
                            recording=self.rec)  # fmt: skip

    def _send_frames(self) -> None:
        if not self._frames:
            return
        if self.two_axis:
            time, hull_angle, joints = (np.concatenate(parts) for parts in zip(*self._frames, strict=True))
            self._send_vehicle_frames(time, hull_angle, joints)
            self._frames = []
            return
        time, hull_angle, angle = (np.concatenate(parts) for parts in zip(*self._frames, strict=True))
        frame_time = rr.TimeColumn(TIMELINE, duration=_nanoseconds(time))
        for body, relative in (("hull", hull_angle), ("turret", angle - hull_angle)):
            pos, quat = self.turret.body_frame(body)
            half = 0.5 * relative
            zero = np.zeros_like(half)
            quats = _quat_mul(np.asarray(quat), np.column_stack([zero, zero, np.sin(half), np.cos(half)]))
            columns = rr.Transform3D.columns(translation=np.tile(pos, (len(time), 1)), quaternion=quats)
            entity = "world/hull" if body == "hull" else "world/hull/turret"
            rr.send_columns(entity, indexes=[frame_time], columns=columns, recording=self.rec)
        self._frames = []

    def finish(self, metrics: dict | None) -> Path:
        """Log the body poses and the metrics document (if any), close the file and check that it is
        complete (:func:`check_complete`); ``metrics = None`` (a failed run) skips the check."""
        try:
            self._send_frames()
            if metrics is not None:
                text = json.dumps(metrics, indent=2)
                doc = rr.TextDocument(f"```json\n{text}\n```", media_type=rr.MediaType.MARKDOWN)
                self.rec.log("metrics", doc, static=True)
        finally:
            self.rec.disconnect()
        if metrics is not None:
            check_complete(self.path)
        return self.path


def check_complete(path: str | Path) -> None:
    """:class:`~turret_stab.errors.OutputError` unless the file at ``path`` is a whole recording.

    rerun's file sink writes on its own thread and never reports a failed write (a full disk, a file-size
    limit): the file is then cut short and lacks the footer that rerun writes last. Opening it with
    rerun's reader reads only that footer (about 2 ms).
    """
    import warnings

    from .errors import OutputError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "RRD file has no footer/manifest: it may be truncated"
            RrdReader(str(path))
    except Exception:
        size = Path(path).stat().st_size if Path(path).exists() else 0
        raise OutputError(
            f"{Path(path).name} was not written completely (it stops after {size} bytes: a full disk or a file-size "
            "limit?)"
        ) from None


def load(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Read the time series of a recording back: entity -> {"time": s, "values": (n,) or (n, k)}.

    Built on rerun's own reader (``RrdReader`` chunks); static data and transforms are skipped.
    Rows are sorted by time.
    """
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.is_static or TIMELINE not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        t = batch.column(TIMELINE).cast("int64").to_numpy() * 1e-9
        lists = batch.column("Scalars:scalars")
        width = len(lists[0]) if len(lists) else 1
        values = np.asarray(lists.flatten().to_numpy(zero_copy_only=False), float).reshape(len(t), width)
        parts.setdefault(chunk.entity_path.lstrip("/"), []).append((t, values))
    out = {}
    for entity, pieces in parts.items():
        t = np.concatenate([p[0] for p in pieces])
        v = np.concatenate([p[1] for p in pieces])
        order = np.argsort(t, kind="stable")
        v = v[order]
        out[entity] = {"time": t[order], "values": v[:, 0] if v.shape[1] == 1 else v}
    return out


def row_counts(path: str | Path) -> dict[str, dict[str, int]]:
    """Per entity: rows on the ``sim_time`` timeline (``"timed"``) and static rows (``"static"``)."""
    counts: dict[str, dict[str, int]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        entry = counts.setdefault(chunk.entity_path.lstrip("/"), {"timed": 0, "static": 0})
        entry["static" if chunk.is_static else "timed"] += chunk.num_rows
    return counts
