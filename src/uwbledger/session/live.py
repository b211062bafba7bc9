"""The session loop on live ranges from ROS 2: subscribe to ranges, localize, allocate, publish.

A robot team publishes its UWB ranges as ``sensor_msgs/Range`` on
``/uwb/tof/n_<i>/n_<j>/distance`` (e.g. ``uwbledger dwm1001 read --ros2``, or the
TIERS lab's nodes); :class:`LiveSource` collects them through a
:class:`~uwbledger.ros2.bridge.Ros2Bridge` and :class:`LiveLoop` steps a
:class:`~uwbledger.session.loop.Session` once per complete tick, publishing the
estimates (``/uwbledger/n_<id>/pose``) and roles (``/uwbledger/roles``) through
the bridge's sink.

Ticks follow the **ranges' own clock** (header stamps), not the host's: tick
``s`` at ``t_first + (s + 1) / loop_hz`` is processed once a range stamped at
least ``max_range_age_s`` later has arrived, so late messages of the window
are in. With all nodes ranging (as in the TIERS setup) passive listening is
emulated from the ToF ranges exactly as in the replay
(:func:`uwbledger.io.recorded.tick_measurements`), so on the same ranges the
live loop produces the same estimates as the replay (tested).

Positions are metres in the relative UWB frame (node 1 at the origin, node 2 on +x).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Iterator, Sequence

import numpy as np

from uwbledger.io.bags import Recording
from uwbledger.io.mapping import Mapping
from uwbledger.io.recorded import tick_measurements
from uwbledger.pipeline.loop import EstimatorConfig
from uwbledger.radio.measurements import TickMeasurements
from uwbledger.ros2.bridge import BridgeSink, Ros2Bridge
from uwbledger.scenario import Scenario, parse_scenario
from uwbledger.session.loop import Session, SessionTick, Sink, Tick

#: the one range topic convention a DDS subscription can follow (DDS has no wildcards)
RANGE_TOPIC = "/uwb/tof/n_{i}/n_{j}/distance"


class LiveSource:
    """The ticks whose window is complete in the ranges received so far by ``bridge``."""

    def __init__(self, mapping: Mapping, bridge: Ros2Bridge, *, keep_s: float = 5.0,
                 t_first: float | None = None) -> None:
        self.ids = list(mapping.node_ids)
        self.bridge, self.keep_s, self.t_first = bridge, float(keep_s), t_first
        self.dt = 1.0 / mapping.loop_hz
        self.max_age_s = mapping.max_range_age_s
        self.next_tick = 0
        self._rec = Recording("dds", {}, {})
        self._pairs = {(a, b) for i, a in enumerate(self.ids) for b in self.ids[i + 1:]}
        bridge.subscribe_ranges(self.ids, both_orders=True, pattern=_pattern(mapping))

    def ticks(self) -> Iterator[Tick]:
        """Every tick complete now (none until every pair has been heard once, as the replay waits)."""
        self._rec = rec = self.bridge.recording(self.keep_s)
        if not rec.ranges:
            return
        if self.t_first is None:
            if not self._pairs <= set(rec.ranges):
                return
            self.t_first = max(float(t[0]) for t, _ in rec.ranges.values())
        newest = max(float(t[-1]) for t, _ in rec.ranges.values())
        while True:
            t = self.t_first + (self.next_tick + 1) * self.dt
            if newest < t + self.max_age_s:
                return
            yield Tick(self.next_tick, t - self.dt, t)
            self.next_tick += 1

    def measure(self, tick: Tick, chain: str, active_ids: tuple[int, ...]) -> TickMeasurements:
        return tick_measurements(self._rec, tick.index, tick.t0, tick.t1, active_ids, self.ids, self.max_age_s)

    def truth(self, tick: Tick) -> np.ndarray | None:
        return None


def live_scenario(mapping: Mapping) -> Scenario:
    """The scenario of a live team: the mapping's nodes (fixed nodes' positions are not used, only heights)."""
    return parse_scenario({
        "name": mapping.name, "rates": {"loop_hz": mapping.loop_hz},
        "roles": {"k": mapping.k, "cost": mapping.cost, "solver": mapping.solver,
                  "always_active": list(mapping.always_active), "hysteresis": mapping.hysteresis},
        "orgs": [{"name": o} for o in mapping.orgs],
        "nodes": [({"id": nd.id, "owner": nd.owner, "fixed": True, "position": [0.0, 0.0, nd.height_m]}
                   if nd.fixed else {"id": nd.id, "owner": nd.owner, "start": [0.0, 0.0, 0.0],
                                     "height_m": nd.height_m}) for nd in mapping.nodes],
    }, check_layout=False)


def live_estimator(mapping: Mapping, variant: str, motion_prior_m: float | None) -> EstimatorConfig:
    if variant == "improved":
        cfg = EstimatorConfig(name="improved", description="improved (live)", aggregate="median",
                              range_bias_m=mapping.range_bias_m, loss="soft_l1", tdoa_loss="soft_l1",
                              cost=mapping.cost, solver=mapping.solver, hysteresis=mapping.hysteresis)
        return replace(cfg, motion_prior_m=float(motion_prior_m)) if motion_prior_m else cfg
    if variant == "paper":
        return EstimatorConfig(name="paper", description="plain (live)", cost=mapping.cost, solver=mapping.solver)
    raise ValueError(f"unknown variant {variant!r}; choose 'improved' or 'paper'")


class LiveLoop:
    """A session on ranges received by ``bridge``; :meth:`poll` runs every tick that is complete."""

    def __init__(self, mapping: Mapping, bridge: Ros2Bridge, *, variant: str = "improved",
                 motion_prior_m: float | None = 0.1, keep_s: float = 5.0, sinks: Sequence[Sink] = (),
                 publish: bool = True, t_first: float | None = None) -> None:
        if mapping.range_bias_from_mocap or mapping.range_bias_from_uwb:
            raise ValueError("a live loop has neither mocap nor the whole recording to calibrate the bias from: "
                             "give estimation.range_bias_m as a number (metres)")
        self.mapping = mapping
        self.ids = list(mapping.node_ids)
        cfg = live_estimator(mapping, variant, motion_prior_m)
        self.results: list[SessionTick] = []
        all_sinks = [*([BridgeSink(bridge, self.ids)] if publish else []), *sinks]
        self.session = Session(live_scenario(mapping), [cfg], sinks=all_sinks, reference=False)
        self.chain = self.session.chains[0]
        self.source = LiveSource(mapping, bridge, keep_s=keep_s, t_first=t_first)

    @property
    def tick(self) -> int:
        """How many ticks have run."""
        return self.source.next_tick

    def poll(self) -> int:
        """Process every tick whose window is complete; returns how many ticks ran."""
        ran = 0
        for tick in self.source.ticks():
            self.results.append(self.session.step(self.source, tick))
            ran += 1
        return ran

    def estimates(self) -> np.ndarray:
        """(ticks, n, 3) estimates so far, metres, UWB frame."""
        return np.array([r.chains[self.chain.cfg.name].est for r in self.results])


def _pattern(mapping: Mapping) -> str:
    """The DDS subscription needs concrete topic names: the TIERS convention unless the mapping differs."""
    default = r"^/uwb/tof/n_(?P<i>\d+)/n_(?P<j>\d+)/distance$"
    if mapping.topics.ranges != default:
        raise ValueError("live subscription supports the topic convention /uwb/tof/n_<i>/n_<j>/distance only "
                         f"(mapping has {mapping.topics.ranges!r})")
    return RANGE_TOPIC
