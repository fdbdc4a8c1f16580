"""tightloop from Python.

- Write a plant: subclass :class:`Driver` (``read``, ``write``, ``safe_stop``) and hand it to
  :func:`run_driver`. The Rust plant runtime speaks the whole contract (session, pacing, hold,
  trip, skips, FINAL, RELEASE, standby, the safe stop on every way out) and calls your
  methods; the interpreter is entered only for them.
- Write a control law: subclass :class:`Law` (``torque``, and ``configure`` if it may refuse
  a run) and hand it to :func:`run_controller`; ``tightloop run --controller-cmd`` launches
  it where the shipped controller goes. The Rust controller runtime does the rest.
- Read a run: :func:`open_run` gives its recording as numpy structured arrays (or pandas
  DataFrames), streamed, and its report rebuilt by the same accounting as ``report.json``.
- The ``tightloop`` command comes with the package: the same program and flags.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import shutil
import tempfile
import weakref
from typing import TYPE_CHECKING, Iterator, Optional, Sequence

from . import _native

if TYPE_CHECKING:  # numpy is imported where arrays are made: a launched plant needs none
    import numpy as np

__all__ = [
    "CONTRACT_VERSION",
    "Driver",
    "Law",
    "LawInput",
    "Outcome",
    "Pacing",
    "Refused",
    "Run",
    "open_run",
    "run_controller",
    "run_driver",
]

#: The version of the contract the runtime speaks.
CONTRACT_VERSION: int = _native.CONTRACT_VERSION


class Refused(Exception):
    """Raise it from :meth:`Driver.configure` to refuse a session; its text is the reason
    the supervisor reports."""


class Pacing(enum.Enum):
    """How the plant waits for each cycle's absolute deadline."""

    #: clock_nanosleep to the deadline.
    SLEEP = "sleep"
    #: Sleep to a margin before it, then spin.
    HYBRID = "hybrid"
    #: Spin on the clock (a core of its own).
    SPIN = "spin"


class Driver:
    """A plant's device. Implement :meth:`read`, :meth:`write` and :meth:`safe_stop`; the
    others are optional.

    The runtime calls, in order: ``configure(session)`` once, ``position()``, ``activate()``,
    then each cycle ``read()`` and ``write(tau)``, then ``deactivate()`` at the end of a run
    that went well; ``safe_stop()`` exactly once on every way out. An exception in a callback
    is a driver fault: the device is stopped safely and the report names the traceback
    (``TimeoutError`` a device timeout, ``OSError`` device I/O, :class:`Refused` from
    ``configure`` a refusal).
    """

    def configure(self, session: dict) -> None:
        """Take the session (a dict: ``rate_hz``, ``period_ns``, ``cycles``,
        ``torque_limit``, ``q0``, ...), or raise :class:`Refused`."""

    def position(self):
        """Where the robot is before it is driven, as ``(q, dq)``. By default, a read."""
        return self.read()

    def activate(self) -> None:
        """Power the drives."""

    def read(self):
        """The joint state now: ``(q, dq)``, two pairs of floats (rad, rad/s)."""
        raise NotImplementedError("a Driver implements read()")

    def write(self, tau) -> None:
        """Apply the two torques ``tau`` (N m) for the coming period."""
        raise NotImplementedError("a Driver implements write(tau)")

    def deactivate(self) -> None:
        """The end of a run that went well, before :meth:`safe_stop`."""

    def safe_stop(self) -> None:
        """Zero torque, or a brake. Must not fail."""
        raise NotImplementedError("a Driver implements safe_stop()")


@dataclasses.dataclass(frozen=True)
class LawInput:
    """One cycle's input to :meth:`Law.torque`, computed by the runtime: numpy arrays of
    float64, two per vector (one per active joint) and 2 x 2 for ``M``."""

    #: The cycle, its time k x period (s), and the period (s).
    k: int
    t: float
    dt: float
    #: Measured joint angles (rad) and rates (rad/s); always finite.
    q: "np.ndarray"
    dq: "np.ndarray"
    #: The reference q_d, q'_d, q''_d at t.
    q_d: "np.ndarray"
    dq_d: "np.ndarray"
    ddq_d: "np.ndarray"
    #: The nominal model at (q, q'): M(q), C(q, q') q', G(q).
    M: "np.ndarray"
    c_dq: "np.ndarray"
    g: "np.ndarray"


class Law:
    """A control law of your own. Implement :meth:`torque`; :meth:`configure` is optional.

    The runtime calls ``configure(setup)`` once, then ``torque(x)`` for every state in cycle
    order (also those it passes over, so that a law whose state depends on its inputs alone
    is deterministic, as the hot standby needs). An exception in ``torque``, or a torque that
    is not finite, is a controller fault of that cycle: no torque is sent, the plant holds,
    and the report quotes the traceback. ``name`` is how the report names the law.
    """

    name: str = "python-law"

    def configure(self, setup: dict) -> None:
        """Take the run (a dict: ``rate_hz``, ``period_s``, ``cycles``, ``torque_limit``), or
        raise :class:`Refused` with the reason."""

    def torque(self, x: LawInput):
        """The two torques (N m, before the clamp) for cycle ``x.k``: an array or a pair."""
        raise NotImplementedError("a Law implements torque(x)")

    def _tightloop_torque(self, k, t, dt, q, dq, target, m, c_dq, g):
        # The runtime's call: tuples in, numpy arrays to the law, a pair of floats out.
        import numpy as np

        q_d, dq_d, ddq_d = target
        x = LawInput(
            k, t, dt, np.array(q), np.array(dq), np.array(q_d), np.array(dq_d), np.array(ddq_d),
            np.array(m), np.array(c_dq), np.array(g),
        )
        tau = np.asarray(self.torque(x), dtype=np.float64).reshape(-1)
        if tau.shape != (2,):
            raise ValueError(f"torque() returned {tau.shape[0]} values: expected two torques (N m)")
        return (float(tau[0]), float(tau[1]))


def run_controller(law: Law, *, args: Optional[Sequence[str]] = None) -> int:
    """Runs ``law`` as a tightloop controller until the run ends, and returns the process's
    exit status (0 the run ended, its faults are the report's; 1 it could not run).

    ``args`` is a controller's command line (``sys.argv[1:]``: what ``tightloop run
    --controller-cmd`` appends: ``--scenario``, ``--prefix``, ``--core``, ``--wait``,
    ``--role``, ...). Bad arguments raise ``ValueError`` naming them. The process is set up
    for real time as the shipped controller is (pinned, SCHED_FIFO, memory locked, PM QoS);
    run no other Python thread in it.
    """
    if not isinstance(law, Law):
        raise TypeError(f"run_controller takes a tightloop.Law, not {type(law).__name__}")
    name = law.name if isinstance(law.name, str) and law.name else type(law).__name__
    # Imported now, not in the first cycle: numpy's import takes a few hundred ms of CPU, which
    # the first state would wait for (the plant holds at cycle 0 until it is answered).
    import numpy  # noqa: F401

    return _native.run_law(law, name, [name, *(args or [])], Refused)


@dataclasses.dataclass(frozen=True)
class Outcome:
    """How a plant's run ended."""

    #: The process's exit status: 0 done (or ``--help``, with nothing run), 3 trip or fault,
    #: 1 error. Bad arguments raise ``ValueError`` instead.
    exit_code: int
    #: Why there was no run (no supervisor, a refused session), or None.
    error: Optional[str] = None
    last_k: int = 0
    misses: int = 0
    skipped: int = 0
    rejected: int = 0
    tripped: bool = False
    stopped_by_command: bool = False
    stopped_by_signal: bool = False
    supervisor_gone: bool = False
    #: The driver's fault in its own words (a traceback), or None.
    fault: Optional[str] = None
    safe_stops: int = 0
    took_over_at: Optional[int] = None
    #: What the callbacks cost the loop per call, interpreter entry included: percentiles of
    #: ``read`` and ``write`` in ns (``count``, ``p50``, ``p90``, ``p99``, ``p999``, ``max``).
    callback_ns: Optional[dict] = None


_OUTCOME_FIELDS = {f.name for f in dataclasses.fields(Outcome)}


def run_driver(
    driver: Driver,
    *,
    args: Optional[Sequence[str]] = None,
    prefix: Optional[str] = None,
    core: Optional[int] = None,
    fifo_priority: Optional[int] = None,
    cpu_dma_latency: Optional[int] = None,
    pacing: Optional[Pacing] = None,
    start_timeout: Optional[float] = None,
    name: str = "python-plant",
) -> Outcome:
    """Runs ``driver`` as a tightloop plant until the run ends, and returns its outcome.

    ``args`` is a plant's command line (``sys.argv[1:]``: ``--prefix``, ``--core``,
    ``--fifo-priority``, ``--cpu-dma-latency``, ``--pacing``, ``--start-timeout``); the
    keywords say the same from Python. Bad arguments raise ``ValueError`` naming them.

    The process is set up for real time as any plant is, and stays so after the call: pinned
    to ``core``, SCHED_FIFO, its memory locked, PM QoS held. Run a plant as a process of its
    own, and run no other Python thread in it: one that holds the interpreter delays each
    callback by up to ``sys.getswitchinterval()`` (5 ms).
    """
    if not isinstance(driver, Driver):
        raise TypeError(f"run_driver takes a tightloop.Driver, not {type(driver).__name__}")
    argv = [name, *(args or [])]
    if pacing is not None and not isinstance(pacing, Pacing):
        raise TypeError(f"pacing is a tightloop.Pacing, not {pacing!r}")
    for flag, value in [
        ("--prefix", prefix),
        ("--core", core),
        ("--fifo-priority", fifo_priority),
        ("--cpu-dma-latency", cpu_dma_latency),
        ("--pacing", pacing.value if pacing else None),
        ("--start-timeout", start_timeout),
    ]:
        if value is not None:
            argv += [flag, str(value)]
    code, outcome, error = _native.run_driver(driver, argv, Refused)
    fields = json.loads(outcome) if outcome else {}
    return Outcome(exit_code=code, error=error, **{k: v for k, v in fields.items() if k in _OUTCOME_FIELDS})


#: Rows per batch when a stream is read.
BATCH_ROWS = 65536

_STREAMS = ("state", "telemetry", "host", "events")
_TABLES = ("trace", "outcomes")


def _structured(batch) -> "np.ndarray":
    """A batch from the native reader, [(name, dtype, data)], as a structured array."""
    import numpy as np

    columns = []
    for name, dtype, data in batch:
        if dtype == "str":
            column = np.empty(len(data), dtype=object)
            column[:] = data
        else:
            column = np.frombuffer(data, dtype=dtype)
        columns.append((name, column))
    out = np.empty(len(columns[0][1]) if columns else 0, dtype=[(n, c.dtype) for n, c in columns])
    for name, column in columns:
        out[name] = column
    return out


def _concatenate(batches: Iterator["np.ndarray"]) -> "np.ndarray":
    import numpy as np

    # The reader always sends one batch at least (an empty one has the columns).
    return np.concatenate(list(batches))


class Run:
    """A supervised run's folder, read from its recording (``run.mcap``).

    ``state``, ``telemetry``, ``host`` and ``events`` are the recorded streams; ``outcomes``
    (every cycle's outcome and cause) and ``trace`` (tracking per cycle) come from the same
    accounting as ``tightloop report``, and ``report`` is that report as a dict. Each is read
    when first asked for; :meth:`batches` streams any of them in constant memory, for a run
    larger than memory. A recording cut off (a supervisor killed) is read as far as it goes,
    and ``report["recording"]["truncated"]`` says so.
    """

    def __init__(self, path: os.PathLike | str):
        self.path = os.fspath(path)
        if not os.path.isdir(self.path):
            raise FileNotFoundError(f"{self.path}: no such run folder")
        if not os.path.isfile(os.path.join(self.path, "run.mcap")):
            raise FileNotFoundError(f"{self.path}: no run.mcap in this folder (not a run folder?)")
        self._scratch: Optional[str] = None
        self._report: Optional[dict] = None
        self._cache: dict = {}

    def _analysed(self) -> str:
        if self._scratch is None:
            scratch = tempfile.mkdtemp(prefix="tightloop-run-")
            weakref.finalize(self, shutil.rmtree, scratch, True)
            self._report = json.loads(_native.analyse(self.path, scratch))
            self._scratch = scratch
        return self._scratch

    @property
    def report(self) -> dict:
        """The report, rebuilt from the recording: equal to the run's report.json."""
        self._analysed()
        return self._report

    def batches(self, name: str, rows: int = BATCH_ROWS) -> Iterator["np.ndarray"]:
        """``name`` (state, telemetry, host, events, outcomes or trace) as structured arrays
        of at most ``rows`` rows each, in recorded order."""
        if name in _STREAMS:
            source = _native.Stream(self.path, name, rows)
        elif name in _TABLES:
            source = _native.Table(os.path.join(self._analysed(), f"{name}.csv"), rows)
        else:
            raise ValueError(f"no {name!r} in a run: one of {', '.join(_STREAMS + _TABLES)}")
        for batch in source:
            yield _structured(batch)

    def array(self, name: str) -> "np.ndarray":
        """``name`` whole, as one structured array."""
        if name not in self._cache:
            self._cache[name] = _concatenate(self.batches(name))
        return self._cache[name]

    def frame(self, name: str):
        """``name`` as a pandas DataFrame (pandas is needed for this one)."""
        import pandas as pd

        return pd.DataFrame.from_records(self.array(name))

    state = property(lambda self: self.array("state"), doc="Every state sample as recorded.")
    telemetry = property(lambda self: self.array("telemetry"), doc="Every controller's telemetry.")
    host = property(lambda self: self.array("host"), doc="Host samples: steal and run-queue wait per core.")
    events = property(lambda self: self.array("events"), doc="The event log; `json` holds each whole.")
    outcomes = property(lambda self: self.array("outcomes"), doc="Each cycle's outcome, cause and lateness.")
    trace = property(lambda self: self.array("trace"), doc="Tracking per cycle (trace.csv).")

    def summary(self) -> dict:
        """The report's headline figures computed here, from the arrays: the outcome counts,
        the jitter and latency percentiles, and the RMSE per case. They agree with
        :attr:`report` (the percentiles to its histograms' 3 significant digits)."""
        import numpy as np

        outcomes = self.outcomes
        names, counts = np.unique(outcomes["outcome"].astype(str), return_counts=True)
        count = dict(zip(names.tolist(), counts.tolist()))
        state = self.state
        # The first sample of each cycle (a duplicate is not counted twice).
        _, first = np.unique(state["k"], return_index=True)
        state = state[np.sort(first)]
        clocked = state[state["ideal_ns"] > 0]
        jitter = clocked["start_ns"].astype(np.int64) - clocked["ideal_ns"].astype(np.int64)
        # Latency of an on-time cycle k: its state published to its torque taken, which the
        # next state the plant woke for carries (k+1, less the cycles it skipped).
        by_k = {int(k): i for i, k in enumerate(state["k"])}
        woke_for = state["k"].astype(np.int64) - state["skipped_before"].astype(np.int64)
        by_woke = {}
        for i, w in enumerate(woke_for.tolist()):
            by_woke.setdefault(w, i)
        on_time = outcomes["k"][outcomes["outcome"] == "on_time"]
        latency = []
        for k in on_time.tolist():
            i, j = by_k.get(k), by_woke.get(k + 1)
            if i is not None and j is not None:
                latency.append(max(0, int(state["torque_taken_ns"][j]) - int(state["published_ns"][i])))
        trace = self.trace
        answered = trace[trace["answered"] == 1]
        case_of = {int(k): int(c) for k, c in zip(state["k"], state["case"])}
        cases = np.array([case_of.get(int(k), -1) for k in answered["k"]])
        rmse = {}
        for case in sorted(set(cases.tolist())):
            rows = answered[cases == case]
            rmse[str(case)] = [float(np.sqrt(np.mean(rows[f"e{j}"] ** 2))) for j in (1, 2)]
        return {
            "cycles": len(outcomes),
            "answered_on_time": count.get("on_time", 0),
            "answered_late": count.get("late", 0),
            "unanswered": count.get("unanswered", 0),
            "rejected": count.get("rejected", 0),
            "skipped_cycles": count.get("skipped", 0),
            "lost_cycles": count.get("lost", 0),
            "deadline_misses": count.get("late", 0) + count.get("unanswered", 0) + count.get("rejected", 0),
            "jitter_ns": _percentiles(jitter),
            "latency_ns": _percentiles(np.array(latency, dtype=np.int64)),
            "rmse": rmse,
        }

    def __repr__(self) -> str:
        return f"tightloop.Run({self.path!r})"


def _percentiles(values: "np.ndarray") -> dict:
    """Nearest-rank percentiles (what an HDR histogram's value_at_quantile reads, before its
    3-digit rounding)."""
    import numpy as np

    if len(values) == 0:
        return {"count": 0}
    ordered = np.sort(values)
    at = lambda q: int(ordered[max(0, int(np.ceil(q * len(ordered))) - 1)])  # noqa: E731
    return {
        "count": len(ordered),
        "p50": at(0.5),
        "p90": at(0.9),
        "p99": at(0.99),
        "p999": at(0.999),
        "max": int(ordered[-1]),
    }


def open_run(path: os.PathLike | str) -> Run:
    """Opens the run folder ``path`` (what ``tightloop run --out`` wrote)."""
    return Run(path)
