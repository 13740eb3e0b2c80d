"""The batch executor: a study's runs as simulations of ``mujoco.batch`` in this process.

``turret-stab compare STUDY --executor batch`` (and ``auto``, the default, whenever every run can): the runs
step as the simulations of one :class:`mujoco.batch.Batch` on ``--jobs`` threads that release the GIL, each
run prepared (parsed, pre-checked, its model compiled: the validation's model, with the identity's userdata,
is the run's) when a slot comes free, in the study's order (:class:`_Feed`), so the first runs start at once
and nothing is held for runs to come. A run of another model layout (MJCF, timestep, vehicle: MjData's
sizes) ends the batch and starts the next; the first run that cannot be a batch simulation sends itself and
the runs after it to local workers (``auto``, one line saying why) or is a ScenarioError (``batch``), the
runs before it kept.

How the compiled callbacks serve every simulation. MuJoCo's callbacks are process-global and are not told
which simulation they serve, so each simulation carries its identity in the last ``mjData.userdata`` value
(slot + 1; the model is compiled with one more userdata value, which the engine never reads). The two
``cfunc`` s here (:func:`batch_callbacks`) read it, look up that slot's run in :data:`TABLE` (the address
of the run's :data:`~turret_stab.plan.RUN` record, the plan built by
:class:`turret_stab.compiled.CompiledCallbacks` exactly as for a single run), write the addresses of the
MjData arrays MuJoCo called them with into the record's fields of the same names
(:data:`~turret_stab.plan.BOUND`: the batch's thread or simulation MjData, not the run's own), and call the
same cached kernels. A slot of 0 (a simulation MuJoCo reset after an instability, which clears userdata) or
an empty row makes the callbacks do nothing, and so does a model whose ``nuserdata`` is not the batch's (read
from the mjModel struct, :func:`nuserdata_offset`): MuJoCo calls made for anything else than the batch's
simulations (a run's set-up compiles its model and calls ``mj_forward``) reach no run, and the callbacks stay
installed for the whole batch (:func:`~turret_stab.model.installed_callbacks` with ``inert_elsewhere``).
Nothing per run runs in Python inside a block of steps; between blocks each run does what
:meth:`ClosedLoop.run` does (its noise and commands for the next block, its checks, its metrics), one block
(1 s of samples) per run at a time, so memory stays bounded by the slots (:data:`SLOTS_PER_THREAD` per
thread).

The slots are two halves (:class:`_Half`), each its own ``mujoco.batch.Batch`` on the same threads, in a
pipeline: while one half steps on a pool thread (MuJoCo releases the GIL; the batch's threads include it),
this thread ends the other half's blocks, fills its free slots with new runs and prepares its next blocks,
then waits for the first (a signal waits for those steps as for any block of steps). The Python work and the
steps overlap; each simulation's arithmetic is what it was, so the outcomes are unchanged.

Outcomes are those of :func:`turret_stab.execution.perform` to the byte: the same scenario, the same
pre-check (once per distinct scenario: runs that differ only by their seed share it), the same model
(compiled once per distinct model and shared by its runs; a run that writes into its model, MuJoCo's own
friction, gets its own), the same kernels and per-block code.
A run's time limit (``RunSpec.time_limit``: ``--run-timeout``, or :func:`~turret_stab.execution.time_limit` of
its steps, as on local workers) counts the wall time since its slot was filled, checked after every block
(MuJoCo's steps and the compiled callbacks are bounded loops: there is no worker to kill, and none is needed):
a run past it is recorded ``timeout``, its slot goes to the next run and the others go on. The runs in a batch share its
wall time (every run's blocks in it count for each of them).
MuJoCo's warning texts reach one handler for all the simulations; a text is given to the simulation that could have
said it in that call (MuJoCo says a warning when its counter leaves 0, and a reset clears the counters); if several
could, by the warning's own text, then in order, and a run among them that had no text yet and ends on MuJoCo's
warning (the one its message quotes might be another's) is run again alone (:func:`perform`) after the batch.
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from typing import Any

import mujoco
import numpy as np

from . import interrupts
from .errors import ScenarioError, SimulationError
from .execution import Outcome, RunSpec, local_executor, outcome_of, perform
from .plan import BOUND, INSTABILITY, STATUS_OK, _reset_error, instability_error, quote_mujoco, raise_status

EXECUTORS = ("auto", "batch", "local")
"""``--executor`` values: batch when every run can (auto), batch or a ScenarioError, spawned processes."""
SLOTS_PER_THREAD = 8
"""Simulations in a batch per thread (a slot is refilled with the next run when its run ends)."""
MODEL_CACHE = 8
"""Compiled models kept for the runs still to come (the most recently used)."""
PHASES = ("prepare", "runs", "blocks", "steps")
"""Where a batch's wall time goes: parsing and pre-checking the runs (each validation model compiled), building
each run's model and loop (noise sources, road, compiled tables), the per-block Python work of every run (noise,
commands, checks, metrics), all on this thread while the other half steps, and the wait for a half's steps (MuJoCo's
batch with the compiled callbacks, on the threads) that the rest did not fill."""

# --- the compiled side -----------------------------------------------------------------------------------
BATCH = np.dtype(
    [("rows", np.int64), ("nsim", np.int64), ("userdata", np.int64), ("userdata_index", np.int64),
     ("nuserdata_at", np.int64), ("nuserdata", np.int64), ("foreign", np.int64)]
    + [(name, np.int64) for name in BOUND],
    align=True,
)  # fmt: skip
"""The batch's table: the address of the slots' rows (one RUN record address per slot, 0: empty) and their
number, where the identity is (mjData.userdata's byte offset in mjData, the value's index), where mjModel
holds nuserdata (byte offset) and the batch models' value (a call with a model of another value is not the
batch's: it does nothing), the calls for a slot outside the batch, and the byte offset in mjData of each
:data:`~turret_stab.plan.BOUND` array pointer."""
TABLE = np.zeros(1, BATCH)
"""The process's batch table (allocated once: the callbacks are compiled around its address)."""
_rows_kept: list[np.ndarray] = []


_OFFSETS: dict[str, int] = {}


def data_offsets(d: mujoco.MjData) -> dict[str, int]:
    """Byte offsets in the mjData struct of the array pointers the callbacks read (the same for every MjData).

    The pointers from ``qpos`` on are consecutive words in the order of :mod:`mujoco.introspect`'s mjData; the
    ``qpos`` word is the one followed by the ``qvel`` pointer. Each offset found is checked against ``d``'s
    own arrays (those of non-zero size); an error if anything does not match.
    """
    if _OFFSETS:
        return _OFFSETS
    import ctypes

    from mujoco.introspect import structs

    names = [f.name for f in structs.STRUCTS["mjData"].fields]
    first = names.index("qpos")
    base = d._address
    qpos, qvel = d.qpos.ctypes.data, d.qvel.ctypes.data

    def word(i: int) -> int:  # one word of the struct at a time: never a read past its end
        return ctypes.c_uint64.from_address(base + 8 * i).value

    qpos_word = 0
    while not (word(qpos_word) == qpos and word(qpos_word + 1) == qvel):  # (mjData.buffer also points at qpos)
        qpos_word += 1
        if qpos_word > 1 << 22:
            raise RuntimeError("mjData.qpos not found in mjData")
    found = {}
    for name in (*BOUND, "userdata"):
        index = names.index(name)
        if any(names[i] == "signature" for i in range(first, index)):
            raise RuntimeError(f"mjData.{name} is not among the struct's array pointers")
        at = qpos_word + index - first
        array = getattr(d, name)
        if array.size and word(at) != array.ctypes.data:
            raise RuntimeError(f"mjData.{name}'s pointer is not where mujoco.introspect puts it")
        found[name] = 8 * at
    _OFFSETS.update(found)
    return _OFFSETS


def nuserdata_offset(m: mujoco.MjModel) -> int:
    """Byte offset of ``nuserdata`` in the mjModel struct: the sizes before it are 8-byte ``mjtSize`` words in
    the order of :mod:`mujoco.introspect`'s mjModel (checked against ``m``'s ``nq`` and ``nuserdata``)."""
    import ctypes

    from mujoco.introspect import structs

    fields = structs.STRUCTS["mjModel"].fields
    names = [f.name for f in fields]
    at = names.index("nuserdata")
    if any(f.type.name != "mjtSize" for f in fields[: at + 1]) or ctypes.sizeof(ctypes.c_int64) != 8:
        raise RuntimeError("mjModel's sizes before nuserdata are not all mjtSize words")
    for name in ("nq", "nuserdata"):
        if ctypes.c_int64.from_address(m._address + 8 * names.index(name)).value != getattr(m, name):
            raise RuntimeError(f"mjModel.{name} is not where mujoco.introspect puts it")
    return 8 * at


def point_table(rows: np.ndarray, m: mujoco.MjModel) -> None:
    """Point :data:`TABLE` at ``rows`` (int64, a RUN record address per slot, 0: empty; kept alive by the caller)
    for simulations of models of ``m``'s layout, the identity in their last userdata value (slot + 1)."""
    offsets = data_offsets(mujoco.MjData(m))
    table = TABLE[0]
    TABLE[:] = 0
    table["rows"], table["nsim"] = rows.ctypes.data, len(rows)
    table["userdata"], table["userdata_index"] = offsets["userdata"], m.nuserdata - 1
    table["nuserdata_at"], table["nuserdata"] = nuserdata_offset(m), m.nuserdata
    for name in BOUND:
        table[name] = offsets[name]


def batch_callbacks() -> tuple[Any, Any]:
    """The process's batch (passive, control) ``cfunc`` s around :data:`TABLE` (compiled at the first call)."""
    if not _CALLBACKS:
        _CALLBACKS.extend(_compile_callbacks())
    return _CALLBACKS[0], _CALLBACKS[1]


_CALLBACKS: list[Any] = []


def _compile_callbacks() -> tuple[Any, Any]:
    import numba
    import numpy as np
    from numba import carray, cfunc, njit, types

    from .jitcache import load

    compiled = load()[0]
    as_pointer, doubles, records = compiled._as_pointer, compiled._doubles, compiled._records
    batch_t, run_t = numba.from_dtype(BATCH), compiled.RUN_T
    table = TABLE.ctypes.data

    @njit(nogil=True, error_model="numpy")
    def word(address):
        return carray(as_pointer(address), 1, np.int64)[0]

    def wrapper(entry):
        call = entry.ctypes

        @cfunc(types.void(types.intp, types.intp), nogil=True, error_model="numpy")
        def callback(model, data):
            t = carray(records(table, batch_t), 1)[0]
            if t.nsim == 0 or word(model + t.nuserdata_at) != t.nuserdata:
                return  # no batch, or a model (and MjData) that is not the batch's
            slot = int(doubles(word(data + t.userdata), t.userdata_index + 1)[t.userdata_index]) - 1
            if slot < 0:  # a simulation MuJoCo reset (userdata cleared): its run is over
                return
            if slot >= t.nsim:
                t.foreign += 1
                return
            address = carray(as_pointer(t.rows), t.nsim, np.int64)[slot]
            if address == 0:
                return
            run = carray(records(address, run_t), 1)[0]  # the MjData arrays of this call (plan.BOUND)
            run.qvel, run.qpos, run.ctrl = word(data + t.qvel), word(data + t.qpos), word(data + t.ctrl)
            run.qfrc_passive, run.sensordata = word(data + t.qfrc_passive), word(data + t.sensordata)
            run.qfrc_constraint, run.qfrc_damper = word(data + t.qfrc_constraint), word(data + t.qfrc_damper)
            run.qacc, run.qfrc_bias, run.xmat = word(data + t.qacc), word(data + t.qfrc_bias), word(data + t.xmat)
            run.ten_length, run.ten_velocity = word(data + t.ten_length), word(data + t.ten_velocity)
            call(data, address)

        return callback

    return wrapper(compiled.passive_entry), wrapper(compiled.control_entry)


# --- the Python side -------------------------------------------------------------------------------------


def model_key(scenario) -> str:
    """What :func:`~turret_stab.scenario.load_model` compiles a scenario's model from (and what the loop writes
    into it: MuJoCo's own friction), as text: scenarios with the same key share one compiled model."""
    from .friction import MujocoFrictionloss

    hull = scenario.hull
    suspended = getattr(hull, "kind", "") == "terrain"
    drives = sorted((a.name, repr(a.drive)) for a in scenario.axes if a.drive is not None)
    frictions = [(a.name, repr(a.friction)) for a in scenario.axes if isinstance(a.friction, MujocoFrictionloss)]
    sim = scenario.sim
    return repr((str(sim.model), sim.timestep, suspended, repr(scenario.vehicle) if suspended else "",
                 repr(scenario.gun), drives, frictions))  # fmt: skip


LAYOUT_SIZES = (
    "nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nsite", "nsensor", "nsensordata", "ntendon", "neq", "nmocap",
    "nuserdata", "nhistory", "nplugin", "npluginstate", "nflex", "nmesh", "ncam", "nlight",
)  # fmt: skip
"""MjModel sizes that decide MjData's layout (with the timestep and integrator: a batch's runs share them)."""


def layout_key(m: mujoco.MjModel, userdata: int = 0) -> tuple:
    """Models with the same key give MjData the same layout: the runs of one batch (``userdata``: the key of
    ``m`` compiled with that many more userdata values, as :func:`~turret_stab.scenario.load_model` adds)."""
    sizes = [getattr(m, s, None) for s in LAYOUT_SIZES]
    sizes[LAYOUT_SIZES.index("nuserdata")] += userdata
    return (*sizes, m.opt.timestep, int(m.opt.integrator))


def unbatchable(scenario, backend: str | None) -> str | None:
    """Why a run of ``scenario`` (on ``backend``, None: the scenario's) cannot be a batch simulation, or None."""
    from .loop import build_observer, numba_installed

    requested = backend or scenario.sim.backend
    if requested == "python":
        return "a run is on the Python backend"
    why = _mujoco_without_batch()
    if why is not None:
        return why
    if not numba_installed():
        return 'the compiled backend needs numba (pip install "turret-stab[fast]")'
    from .jitcache import CompileError, load

    try:
        compiled = load()[0]
    except CompileError as exc:
        return f"the compiled backend is not possible: {exc}"
    from .controller import DiscreteController

    for axis in scenario.axes:  # as plan.unsupported decides it for a built loop (the classes built decide)
        if type(axis.friction) not in compiled.FRICTION_KINDS:
            return f"the {axis.name} axis's friction model {type(axis.friction).__name__} has no compiled form"
        built = axis.controller.build(scenario.sim.period, 1.0) if axis.controller is not None else None
        if built is not None and type(built) is not DiscreteController:
            return f"the {axis.name} axis's controller {type(axis.controller).__name__} has no compiled form"
        for spec in axis.observers:
            obs = build_observer(spec, scenario.sim.period, 1.0)
            if type(obs) not in compiled.OBSERVER_KINDS:
                return f"observer {spec.name!r} ({type(obs).__name__}) has no compiled form"
    return None


def _plugins_load(plugins: tuple[str, ...]) -> Exception | None:
    """Import a run's plugins as :func:`~turret_stab.execution.perform` does; what they raised, or None. Once per
    study: a second import of a plugin that failed half-way would raise something else (a kind it had registered
    is "already registered"), not what the plugin raises in a fresh process, as on a local worker's first run."""
    from .plugins import load_all

    try:
        load_all(list(plugins), "plugin", indexed=False)
    except Exception as exc:  # as perform: the runs' outcome (outcome_of) says why
        interrupts.check()
        return exc
    return None


def _mujoco_without_batch() -> str | None:
    """What this MuJoCo lacks that the batch needs (``mujoco.batch`` with per-simulation models), or None."""
    try:
        import mujoco.batch as mb
    except ImportError:
        return f"MuJoCo {mujoco.__version__} has no mujoco.batch"
    if not all(hasattr(mb.Batch, a) for a in ("set_models", "reset", "bind")) or not hasattr(mujoco, "mju_warningText"):
        return f"MuJoCo {mujoco.__version__}'s mujoco.batch lacks per-simulation models (set_models)"
    return None


_now: Callable[[], float] = time.monotonic
"""The clock of the runs' time limits (s; a test moves it)."""


def timeout_message(limit: float) -> str:
    """The message of a batch run that ran past its time limit (``limit`` s), worded as a local worker's."""
    return (f"ran past its time limit of {limit:.0f} s wall time; its simulation was stopped between two blocks of "
            "its batch (--run-timeout sets the limit)")  # fmt: skip


@dataclasses.dataclass
class _Run:
    """A run in a slot of the batch: its loop, metrics and progress (in MuJoCo steps)."""

    spec: RunSpec
    loop: Any
    metrics: Any
    done: int = 0
    nstep: int = 0
    messages: list[str] = dataclasses.field(default_factory=list)
    started: float = dataclasses.field(default_factory=lambda: _now())
    """:data:`_now` when the run filled its slot: its time limit (``spec.time_limit``) counts from there."""
    ambiguous: bool = False
    """Its first warning text came in a call where another simulation could have said it too."""

    def overdue(self, now: float) -> bool:
        """Whether the run has been in the batch longer than its time limit (wall time, s)."""
        limit = self.spec.time_limit
        return limit is not None and now - self.started > limit


class Prepared:
    """The study's runs parsed and pre-checked, once per distinct scenario (runs differing only by seed share
    it), with the outcomes already known (refused, error)."""

    def __init__(self) -> None:
        self._scenarios: dict[str, Any] = {}
        self._checks: dict[str, str | None] = {}

    @staticmethod
    def _key(spec: RunSpec) -> str:
        rest = {k: v for k, v in spec.overrides.items() if k != "seed"}
        return repr((spec.base, sorted(rest.items(), key=lambda kv: kv[0]), spec.duration, spec.backend))

    def scenario(self, spec: RunSpec) -> tuple[Any | None, Outcome | None]:
        """(the run's scenario, None) or (None, its outcome: refused or error), as :func:`perform` gives them.
        Call it inside :func:`~turret_stab.scenario.model_memo` to compile each validation model once."""
        from .scenario import load_scenario
        from .stability import closed_loop_poles

        key = self._key(spec)
        overrides = spec.overrides if spec.backend is None else {**spec.overrides, "sim.backend": spec.backend}
        try:
            base = self._scenarios.get(key)
            if base is None:
                base = self._scenarios[key] = load_scenario(spec.base, overrides, duration=spec.duration)
            seed = overrides.get("seed", base.seed)
            scenario = base if seed == base.seed else dataclasses.replace(base, seed=seed)
            if not spec.allow_unstable:
                if key not in self._checks:
                    check = closed_loop_poles(scenario)
                    self._checks[key] = None if check.stable else check.message()
                if self._checks[key] is not None:
                    return None, Outcome(spec.key, "refused", message=self._checks[key])
            return scenario, None
        except ScenarioError as exc:
            return None, outcome_of(spec.key, exc)
        except Exception as exc:  # as perform: any failure of one run is its outcome
            interrupts.check()
            return None, outcome_of(spec.key, exc)


class BatchExecutor:
    """Runs specs as simulations of ``mujoco.batch`` on ``workers`` threads (:mod:`turret_stab.batch`).

    ``mode`` "auto": at the first run that cannot be a batch simulation, ``warn`` gets one line saying why and
    it and every run after it go to :func:`~turret_stab.execution.local_executor` instead; "batch": that is a
    ScenarioError (the runs before it have their outcomes).
    """

    def __init__(self, workers: int, mode: str = "auto", warn: Callable[[str], None] | None = None,
                 slots: int | None = None) -> None:  # fmt: skip
        if mode not in ("auto", "batch"):
            raise ValueError(f"mode: expected 'auto' or 'batch' (got {mode!r})")
        self.workers, self.mode, self.warn = workers, mode, warn
        self.slots = slots or SLOTS_PER_THREAD * workers
        self.fallback: Any = None
        """The local executor auto fell back to (kept for the next :meth:`execute`), or None."""
        self.reason: str | None = None
        """Why auto fell back, or None."""
        self.timings = dict.fromkeys(PHASES, 0.0)
        """Wall-clock s spent in each of :data:`PHASES` (what a benchmark reports)."""

    @property
    def where(self) -> str:
        """Where the runs ran, for a study's provenance: the batch's threads, or the local workers it fell back to."""
        if self.fallback is not None:
            return f"{self.fallback.workers} local worker(s)"
        return f"mujoco.batch on {self.workers} thread(s) in this process"

    def close(self) -> None:
        if self.fallback is not None:
            self.fallback.close()

    def execute(self, specs: Sequence[RunSpec], done: Callable[[Outcome], None]) -> None:
        if self.fallback is not None:
            self.fallback.execute(specs, done)
            return
        import scipy.linalg  # noqa: F401  (scipy's own BLAS loaded before the limit: it limits the loaded ones only)
        from threadpoolctl import threadpool_limits

        from .scenario import model_memo

        # One BLAS thread while the batch runs: BLAS threads (numpy's and scipy's OpenBLAS each have their own) woken
        # by a set-up's small matrices spin on the cores MuJoCo's threads step on (a study through the API: 6-17%
        # slower; the CLI sets the same before numpy loads, execution.SINGLE_THREADED). Restored after.
        with model_memo(userdata=1), threadpool_limits(limits=1, user_api="blas"):
            feed = _Feed(specs, done, self.timings)
            while feed.more():
                _BatchRun(feed, self.workers, self.slots, done, self.timings).run()
            if feed.unbatchable is None:
                return
        spec, why = feed.unbatchable
        if self.mode == "batch":
            ran = f" (the {feed.started} runs before it ran and are kept)" if feed.started else ""
            raise ScenarioError([f"--executor batch: run {spec.key} cannot be a batch simulation: {why}{ran}"])
        self.reason = why
        if self.warn is not None:
            self.warn(f"runs not in a batch ({why}): on local workers instead")
        self.fallback = local_executor(self.workers)
        self.fallback.execute(feed.rest(), done)


class _Feed:
    """A study's runs prepared one at a time, in order, as slots come free: each run parsed, pre-checked and its
    model compiled when it is about to start (inside the executor's model memo, so the validation's model is
    the run's), the outcomes known without running (plugins that fail, refused, error) given to ``done`` on the
    way. A run of another model layout than the batch's ends the batch (it starts the next); the first run that
    cannot be a batch simulation ends the feed (:attr:`unbatchable`; :meth:`rest` is it and the runs after)."""

    def __init__(self, specs: Sequence[RunSpec], done: Callable[[Outcome], None], timings: dict[str, float]) -> None:
        self.pending = deque(specs)
        self.done, self.timings = done, timings
        self.prepared = Prepared()
        self.plugins: dict[tuple[str, ...], Exception | None] = {}
        self.carry: tuple[RunSpec, Any, Any] | None = None
        """A prepared run waiting for the next batch (its layout differs from the last one's)."""
        self.unbatchable: tuple[RunSpec, str] | None = None
        """(the first run that cannot be a batch simulation, why), or None."""
        self.started = 0
        """Runs handed to a batch so far."""

    def more(self) -> bool:
        """Whether a batch can start: a prepared run is waiting, or one can be prepared."""
        if self.carry is None and self.unbatchable is None:
            self.carry = self._prepare_next()
        return self.carry is not None

    def next(self, layout: tuple | None) -> tuple[RunSpec, Any, Any] | None:
        """The next run (spec, scenario, its model) of model layout ``layout`` (None: any), or None: none left, or
        the next one is for another batch (kept for it)."""
        start = time.perf_counter()
        try:
            if self.carry is None and self.unbatchable is None:
                self.carry = self._prepare_next()
            run = self.carry
            if run is None or (layout is not None and layout_key(run[2].model) != layout):
                return None
            self.carry = None
            self.started += 1
            return run
        finally:
            self.timings["prepare"] += time.perf_counter() - start

    def rest(self) -> list[RunSpec]:
        """The runs not started: the one that could not be a batch simulation and those after it."""
        first = [self.unbatchable[0]] if self.unbatchable is not None else []
        return [*first, *self.pending]

    def _prepare_next(self) -> tuple[RunSpec, Any, Any] | None:
        from .scenario import load_model

        while self.pending:
            spec = self.pending.popleft()
            if spec.plugins:
                if spec.plugins not in self.plugins:
                    self.plugins[spec.plugins] = _plugins_load(spec.plugins)
                failed = self.plugins[spec.plugins]
                if failed is not None:  # its plugins fail to load: perform's outcome says how
                    self.done(outcome_of(spec.key, failed))
                    continue
            scenario, outcome = self.prepared.scenario(spec)
            if outcome is not None:
                self.done(outcome)
                continue
            try:
                why = unbatchable(scenario, spec.backend)
            except Exception:  # a component's build raised: so does the run's loop in its slot, its outcome (perform's)
                interrupts.check()
                why = None
            if why is not None:
                self.unbatchable = (spec, why)
                return None
            return spec, scenario, load_model(scenario, userdata=1)
        return None


@dataclasses.dataclass
class _Half:
    """Half of a batch's slots, a ``mujoco.batch.Batch`` of its own: stepped while the other half's Python runs."""

    batch: Any
    first: int
    """The batch-wide slot of its first simulation (the identity in userdata is slot + 1)."""
    models: list[mujoco.MjModel]
    slots: list[_Run | None] = dataclasses.field(default_factory=list)
    by_nstep: dict[int, list[int]] = dataclasses.field(default_factory=dict)
    """Its simulations (indices in the half) by the steps of their next block."""
    failed: dict[int, str] = dataclasses.field(default_factory=dict)
    """MuJoCo's error by simulation of its last steps."""
    stepped: bool = False
    """Its blocks stepped and not yet ended (:meth:`_BatchRun._service`)."""

    def __post_init__(self) -> None:
        self.slots = [None] * len(self.models)


class _BatchRun:
    """One batch: the feed's runs of one model layout in slots refilled as runs end."""

    def __init__(self, feed: _Feed, workers: int, slots: int, done: Callable[[Outcome], None],
                 timings: dict[str, float]) -> None:  # fmt: skip
        self.feed, self.workers, self.slots, self.done, self.timings = feed, workers, slots, done, timings
        self.models: OrderedDict[str, Any] = OrderedDict()
        self.again: list[RunSpec] = []
        """Runs that ended on a MuJoCo warning whose text might be another's: run alone after the batch."""

    def model(self, scenario, validated: Any) -> Any:
        """The run's compiled model: ``validated`` (its validation's, with the identity's userdata), or, for a run
        that writes into its model (MuJoCo's own friction), one of its own, compiled once while it is in use."""
        from .friction import MujocoFrictionloss
        from .scenario import load_model

        if not any(isinstance(a.friction, MujocoFrictionloss) for a in scenario.axes):
            return validated
        key = model_key(scenario)
        tm = self.models.get(key)
        if tm is None:
            tm = self.models[key] = load_model(scenario, userdata=1, shared=False)
            while len(self.models) > MODEL_CACHE:
                self.models.popitem(last=False)
        else:
            self.models.move_to_end(key)
        return tm

    def run(self) -> None:
        first = self.feed.next(None)
        if first is not None:
            self._run_group(first)
        from .scenario import model_memo

        for spec in self.again:  # (the batch's callbacks lifted: perform installs the run's own)
            with model_memo():  # its models its own, as in a serial run (MuJoCo's friction writes into its model)
                self.done(perform(spec))

    def _run_group(self, first_run: tuple[RunSpec, Any, Any]) -> None:
        """The batch's runs in two halves (one when a single simulation fits): while one half steps on the
        threads (MuJoCo releases the GIL), this thread does the other half's Python work (its blocks' ends,
        the runs that fill its free slots, its next blocks), so the two overlap."""
        import threading
        from concurrent.futures import ThreadPoolExecutor

        import mujoco.batch as mb

        from .model import installed_callbacks

        self.waiting = [first_run]
        self.more = True
        nsim = min(self.slots, 1 + len(self.feed.pending))  # at most the runs left
        first = first_run[2].model
        self.layout = layout_key(first)
        self.rows = rows = np.zeros(nsim, dtype=np.int64)  # each slot's RUN record address (0: empty)
        _rows_kept[:] = [rows]
        sizes = [nsim - nsim // 2, nsim // 2] if nsim > 1 else [1]
        halves = [_Half(mb.Batch(first, n, nthread=self.workers, persistent=True), sum(sizes[:h]), [first] * n)
                  for h, n in enumerate(sizes)]  # fmt: skip
        passive, control = batch_callbacks()
        point_table(rows, first)
        table = TABLE[0]
        main = threading.get_ident()
        self.messages: list[str] = []

        def warned(text: str) -> None:  # the batch's threads' warnings (this thread's are its set-ups')
            if threading.get_ident() != main:
                self.messages.append(text)

        stepping: _Half | None = None
        future = None
        pool = ThreadPoolExecutor(1, thread_name_prefix="turret-stab-batch")
        try:
            with installed_callbacks(passive.ctypes, control.ctypes, warned, inert_elsewhere=True):
                try:
                    turn = 0
                    while True:
                        half = halves[turn % len(halves)]
                        turn += 1
                        if half is stepping:  # one half: its step ends first
                            self._finish(stepping, future)
                            stepping = future = None
                        ready = self._service(half)
                        if stepping is not None:
                            self._finish(stepping, future)
                            stepping = future = None
                        if ready:
                            stepping, future = half, pool.submit(self._step, half)
                        elif not any(h.stepped or any(h.slots) for h in halves):
                            return
                        interrupts.check()
                finally:  # (an exception here while a half steps): its steps end before the callbacks and lock go
                    with interrupts.deferred():
                        pool.shutdown()
        finally:
            pool.shutdown()
            table["rows"] = table["nsim"] = 0
            for half in halves:
                del half.batch

    def _step(self, half: _Half) -> None:
        """The half's next blocks of steps (on the pool's thread: the batch's threads include it)."""
        import mujoco.batch as mb

        batch = half.batch
        half.failed = {}
        for nstep, ids in half.by_nstep.items():
            before = batch.warning[ids, :, 1].copy()
            said = len(self.messages)
            try:
                batch.step(ids=ids, nstep=nstep)
            except mb.SimulationError as exc:
                half.failed.update({i: batch.error(i) for i in exc.ids})
            if len(self.messages) > said:
                self._attribute(batch, ids, before, self.messages[said:], half.slots)

    def _finish(self, half: _Half, future) -> None:
        """Wait for ``half``'s steps (signals wait for them as for a block of steps); its blocks are then over."""
        clock = time.perf_counter()
        with interrupts.deferred():
            future.result()
        self._lap("steps", clock)
        half.stepped = True
        if TABLE[0]["foreign"]:
            raise RuntimeError(f"the batch callbacks were called {int(TABLE[0]['foreign'])} times with a "
                               "simulation outside the batch")  # fmt: skip

    def _service(self, half: _Half) -> bool:
        """This thread's work on ``half`` while the other steps: the ends of its last blocks, new runs in its free
        slots, its next blocks prepared. True if it has blocks to step."""
        clock = time.perf_counter()
        slots, batch = half.slots, half.batch
        if half.stepped:
            half.stepped = False
            for i, run in enumerate(slots):
                if run is None:
                    continue
                try:
                    over = self._after_block(i, run, batch, half.failed.get(i))
                except Exception as exc:  # as perform: any failure of one run is its outcome
                    interrupts.check()
                    self.done(outcome_of(run.spec.key, exc))
                    over = True
                if over:
                    self._empty(half, i)
        clock = self._lap("blocks", clock)
        if self._refill(half):
            batch.set_models(half.models)
        clock = self._lap("runs", clock)
        half.by_nstep = {}
        for i, run in enumerate(slots):
            if run is None:
                continue
            loop = run.loop
            try:
                loop.prepare_block(run.done)
            except Exception as exc:  # as perform: any failure of one run is its outcome
                interrupts.check()
                self.done(outcome_of(run.spec.key, exc))
                self._empty(half, i)
                continue
            run.nstep = min(loop.block_samples * loop.scenario.sim.steps_per_control, loop.n_steps - run.done)
            half.by_nstep.setdefault(run.nstep, []).append(i)
        self._lap("blocks", clock)
        return bool(half.by_nstep)

    def _empty(self, half: _Half, i: int) -> None:
        """Free ``half``'s slot ``i`` (its run is over): the callbacks run nothing for it."""
        self.rows[half.first + i] = 0
        half.slots[i] = None

    def _refill(self, half: _Half) -> bool:
        """Start the feed's next runs in ``half``'s free slots; True if any started."""
        from .loop import ClosedLoop
        from .metrics import MetricsAccumulator

        prepared_before = self.timings["prepare"]
        refilled = False
        batch, ud_index = half.batch, half.models[0].nuserdata - 1
        userdata = batch.bind("userdata")
        for i in range(len(half.slots)):
            if half.slots[i] is None and self.more and not self.waiting:
                got = self.feed.next(self.layout)
                self.more = got is not None
                self.waiting += [got] if self.more else []
            if half.slots[i] is not None or not self.waiting:
                continue
            spec, scenario, validated = self.waiting.pop()
            tm = self.model(scenario, validated)
            try:
                loop = ClosedLoop(scenario, turret=tm)
            except Exception as exc:  # as perform: any failure of one run is its outcome
                interrupts.check()
                self.done(outcome_of(spec.key, exc))
                continue
            batch.reset(ids=[i], stage=mujoco.mjtStage.mjSTAGE_NONE)
            mujoco.mj_getState(tm.model, loop.data, batch.state[i], mujoco.mjtState.mjSTATE_INTEGRATION)
            slot = half.first + i
            userdata[i, ud_index] = slot + 1
            half.models[i] = tm.model
            self.rows[slot] = loop.native.plan.address
            half.slots[i] = _Run(spec, loop, MetricsAccumulator(scenario))
            refilled = True
        self.timings["runs"] -= self.timings["prepare"] - prepared_before  # (the feed's time is its own)
        return refilled

    def _lap(self, phase: str, since: float) -> float:
        now = time.perf_counter()
        self.timings[phase] += now - since
        return now

    @staticmethod
    def _attribute(batch, ids: list[int], before: np.ndarray, messages: list[str], slots: list[_Run | None]) -> None:
        """Give MuJoCo's warning texts of a call to the simulations that could have said them: a counter that left 0
        (MuJoCo says a warning then) or fell (a reset clears them). ``before``: the counters of ``ids`` before it."""
        after = batch.warning[ids, :, 1]
        said = [i for i, b, a in zip(ids, before, after, strict=True) if ((b == 0) & (a > 0)).any() or (a < b).any()]
        if not said:
            return
        if len(said) > 1:  # whose text is whose cannot be told for sure: a run whose first text it is may be wrong
            for i in said:
                slots[i].ambiguous = slots[i].ambiguous or not slots[i].messages
        texts = {}
        for i in said:
            kinds = np.flatnonzero(batch.warning[i, :, 1])
            texts[i] = [mujoco.mju_warningText(int(k), int(batch.warning[i, k, 0])) for k in kinds]
        for message in messages:
            owner = next((i for i in said if any(message.startswith(t) for t in texts[i])), said[0])
            slots[owner].messages.append(message)

    def _after_block(self, slot: int, run: _Run, batch, error: str | None) -> bool:
        """What :meth:`ClosedLoop.run` does after a block, for the run in ``slot``; True if the run is over."""
        loop = run.loop
        sim = loop.scenario.sim
        if error is not None:
            self.done(Outcome(run.spec.key, "error", message=f"MuJoCo: {error}"))
            return True
        plan = loop.native.plan
        try:
            try:
                if plan.status() != STATUS_OK:
                    raise_status(plan.run[0], loop)
                warning = batch.warning[slot]  # (info, number) per kind
                counts = [(int(warning[int(k), 1]), int(warning[int(k), 0])) for k in INSTABILITY]
                last = plan.last_sample()
                if last > 0 and any(number > 0 for number, _ in counts):  # the loop's reset check
                    raise _reset_error(last * sim.period)
                error = instability_error(counts, float(batch.bind("time")[slot]), run.messages)
                if error is not None:
                    raise error
            except SimulationError as exc:
                if run.ambiguous:  # the MuJoCo text its message would quote might be another run's
                    self.again.append(run.spec)
                    return True
                quote_mujoco(exc, run.messages)
                raise
            run.done += run.nstep
            block_rows = run.nstep // sim.steps_per_control
            loop.complete_block(block_rows)
            try:
                loop._check_block(block_rows)
            finally:
                loop._flush([run.metrics.add], block_rows)
        except SimulationError as exc:
            self.done(Outcome(run.spec.key, "diverged", message=str(exc)))
            return True
        if run.done < loop.n_steps:
            if not run.overdue(_now()):
                return False
            self.done(Outcome(run.spec.key, "timeout", message=timeout_message(run.spec.time_limit)))
            return True
        self.done(Outcome(run.spec.key, "ok", metrics={**run.metrics.result(), "backend": loop.backend}))
        return True
