"""The one tick loop of every session: a source's measurements through the chains, each tick to the sinks.

``uwbledger run`` (simulated), ``uwbledger replay`` (a recording) and the live
loop (ranges over ROS 2) differ only in their :class:`Source` and their
:class:`Sink` list; :func:`run_session` is the loop they share::

    for tick in source.ticks():
        measurements = {chain: source.measure(tick, chain, chain's active set)}
        result = pipeline.step(tick, measurements, source.truth(tick))   # localize, ledger, roles
        for sink in sinks: sink.on_tick(result)

Tick ``s`` closes the measurement window ``(t0, t1]`` (seconds on the source's
clock); its time stamp is ``t1``. The ledger is the chains' port (a
:class:`~uwbledger.pipeline.ledger_link.LedgerLink` on the primary chain): the
roles for tick ``s + 1`` are read back from it.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Protocol, Sequence

import numpy as np

from uwbledger.errors import UwbledgerError
from uwbledger.pipeline.ledger_link import LedgerLink
from uwbledger.pipeline.loop import ChainTick, EstimatorConfig, Pipeline, UwbChain
from uwbledger.radio.measurements import TickMeasurements
from uwbledger.scenario import Scenario
from uwbledger.session.ticks import TickClock
from uwbledger.trust.owners import Owners


@dataclass(frozen=True)
class Tick:
    """One tick of a source's clock: index ``s`` and its measurement window ``(t0, t1]``, seconds."""

    index: int
    t0: float
    t1: float


@dataclass(frozen=True)
class SessionTick:
    """What every sink receives after a tick."""

    tick: int
    t: float  #: the tick's time stamp (end of its window), seconds
    chains: dict[str, ChainTick]  #: per chain, primary first
    reference_active: tuple[int, ...] | None  #: the reference allocation (ids) when the source knows the truth
    truth: np.ndarray | None  #: (n, 3) ground truth at ``t``, metres, or None
    measurements: Mapping[str, TickMeasurements]  #: per chain, what it measured with

    @property
    def primary(self) -> ChainTick:
        return next(iter(self.chains.values()))

    @property
    def primary_measurements(self) -> TickMeasurements:
        return next(iter(self.measurements.values()))


class Source(Protocol):
    """Where a session's measurements come from (simulator, recording, live ranges)."""

    def ticks(self) -> Iterable[Tick]:
        """The ticks to run, in order (may block for live data; ends when the source does)."""
        ...

    def measure(self, tick: Tick, chain: str, active_ids: tuple[int, ...]) -> TickMeasurements:
        """The measurements of ``tick``'s window taken by chain ``chain`` with ``active_ids`` ranging actively."""
        ...

    def truth(self, tick: Tick) -> np.ndarray | None:
        """Ground truth (n, 3) metres at ``tick.t1`` in scenario node order, or None if unknown."""
        ...


class Sink(Protocol):
    """What takes each tick of a session (result collector, live view, ROS 2 bridge, pacer...)."""

    def on_tick(self, tick: SessionTick) -> None:
        """Called once per tick, in order, after every chain has finished the tick."""
        ...

    def finish(self) -> None:
        """Called once after the last tick of a session that ran to its end."""
        ...


@dataclass
class SessionStats:
    """CPU time of the calling thread spent in the loop's stages, seconds (the sinks are in ``loop_s``)."""

    ticks: int = 0
    measure_s: float = 0.0  #: the source's measure() and truth()
    step_s: float = 0.0  #: the chains (localize, allocate, ledger) and the reference
    loop_s: float = 0.0  #: the whole loop
    solver_stats: dict[str, dict] = field(default_factory=dict)  #: per chain, the solves' counters


class Session:
    """Chains (the first is primary, on the ledger if one is given) stepped tick by tick over a source."""

    def __init__(self, scenario: Scenario, estimators: Sequence[EstimatorConfig], *, ledger: LedgerLink | None = None,
                 sinks: Sequence[Sink] = (), executor: Executor | None = None, reference: bool = True,
                 start: np.ndarray | None = None, owners: Owners | None = None) -> None:
        """``reference``: compute the ground-truth reference allocation when the source gives truth.
        ``start`` (n, 3) m: every chain's prior for tick 0 (e.g. the surveyed start layout).
        ``owners``: what the organisations record for the primary chain (lies, evidence, suspects)."""
        self.scenario = scenario
        self.chains = [UwbChain(scenario, c, ledger if i == 0 else None, owners if i == 0 else None)
                       for i, c in enumerate(estimators)]
        if start is not None:
            for c in self.chains:
                c.prev = np.array(start, dtype=float, copy=True)
                c.prev_ok = np.ones(scenario.n, bool)
        self.pipeline = Pipeline(scenario, self.chains, executor)
        self.ledger = ledger
        self.sinks = list(sinks)
        self.reference = reference
        self.stats = SessionStats()
        self.clock = TickClock(1.0 / scenario.loop_hz)  #: every tick's wall and CPU time

    def step(self, source: Source, tick: Tick) -> SessionTick:
        """Measure, localize, record and allocate one tick on every chain; hand it to the sinks."""
        cpu = time.thread_time
        self.clock.start()
        c0 = cpu()
        meas = {c.cfg.name: source.measure(tick, c.cfg.name, c.next_active) for c in self.chains}
        c1 = cpu()
        truth = source.truth(tick)
        res = self.pipeline.step(tick.index, tick.t1, meas, truth if self.reference else None)
        self.stats.measure_s += c1 - c0
        self.stats.step_s += cpu() - c1
        self.stats.ticks += 1
        self.clock.stop()
        out = SessionTick(res.tick, res.t, res.chains, res.reference_active, truth, meas)
        for sink in self.sinks:
            sink.on_tick(out)
        return out

    def finish(self) -> None:
        """After the last tick: the ledger's last tick made durable, the sinks told."""
        if self.ledger is not None:
            self.ledger.finish()
        for sink in self.sinks:
            sink.finish()
        self.stats.solver_stats = {c.cfg.name: dict(vars(c.stats)) for c in self.chains}


class StoppedError(UwbledgerError, RuntimeError):
    """A session was asked to stop before it had two ticks to write (nothing but its set-up exists)."""


class StopRequest:
    """Asks a running session to end at the next tick boundary (set from a signal handler, a UI, a test).

    The tick under way is finished (every chain, the ledger, the sinks); no further tick starts.
    """

    def __init__(self) -> None:
        self.reason: str | None = None  #: why, e.g. "SIGINT"; None while not requested
        self.signum: int | None = None  #: the signal number when a signal asked

    def request(self, reason: str, signum: int | None = None) -> None:
        """Ask to stop (the first request's reason is kept)."""
        if self.reason is None:
            self.reason, self.signum = reason, signum

    def __bool__(self) -> bool:
        return self.reason is not None


def run_session(source: Source, sinks: Sequence[Sink], ledger: LedgerLink | None, *, scenario: Scenario,
                estimators: Sequence[EstimatorConfig], executor: Executor | None = None, reference: bool = True,
                start: np.ndarray | None = None, stop: StopRequest | None = None,
                owners: Owners | None = None) -> Session:
    """Run every tick of ``source`` through the chains of ``estimators`` (primary first, on ``ledger``,
    its records made by ``owners``) and hand each tick to ``sinks``; returns the finished :class:`Session`
    (its stats and chains).

    ``stop``: once requested, the loop ends after the tick under way; the session is finished as after
    a last tick (ledger durable, sinks told), and ``session.stats.ticks`` says how many ran."""
    session = Session(scenario, estimators, ledger=ledger, sinks=sinks, executor=executor, reference=reference,
                      start=start, owners=owners)
    c0 = time.thread_time()
    for tick in source.ticks():
        if stop:
            break
        session.step(source, tick)
    session.stats.loop_s = time.thread_time() - c0
    session.finish()
    return session
