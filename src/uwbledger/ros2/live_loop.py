"""The 5 Hz loop on live ranges from ROS 2: subscribe to ranges, localize, allocate, publish.

A robot team publishes its UWB ranges as ``sensor_msgs/Range`` on
``/uwb/tof/n_<i>/n_<j>/distance`` (e.g. ``uwbledger dwm1001 read --ros2``, or the
TIERS lab's nodes); :class:`LiveLoop` collects them through a
:class:`~uwbledger.ros2.bridge.Ros2Bridge`, runs the pipeline's chain
(:class:`uwbledger.pipeline.loop.Pipeline`) once per tick and publishes the
estimates (``/uwbledger/n_<id>/pose``) and roles (``/uwbledger/roles``).

Ticks follow the **ranges' own clock** (header stamps), not the host's: tick
``s`` at ``t_first + (s + 1) / loop_hz`` is processed once a range stamped at
least ``max_range_age_s`` later has arrived, so late messages of the window
are in. With all nodes ranging (as in the TIERS setup) passive listening is
emulated from the ToF ranges exactly as in ``uwbledger replay``
(:func:`uwbledger.io.replay.tick_measurements`), so on the same ranges the live
loop produces the same estimates as the replay (tested).

Positions are metres in the relative UWB frame (node 1 at the origin, node 2 on +x).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from uwbledger.io.replay import Mapping, tick_measurements
from uwbledger.ros2.bridge import Ros2Bridge


class LiveLoop:
    """Pipeline on ranges received by ``bridge`` (which must already be subscribed or is subscribed here)."""

    def __init__(self, mapping: Mapping, bridge: Ros2Bridge, *, variant: str = "improved",
                 motion_prior_m: float | None = 0.1, keep_s: float = 5.0,
                 on_tick: Callable[[Any], None] | None = None, publish: bool = True,
                 t_first: float | None = None) -> None:
        from dataclasses import replace

        from uwbledger.pipeline.loop import EstimatorConfig, Pipeline, UwbChain
        from uwbledger.scenario import parse_scenario

        if mapping.range_bias_from_mocap:
            raise ValueError("a live loop has no mocap: give estimation.range_bias_m as a number (metres)")
        self.mapping = mapping
        self.bridge = bridge
        self.ids = list(mapping.node_ids)
        self.dt = 1.0 / mapping.loop_hz
        self.keep_s = float(keep_s)
        self.on_tick = on_tick
        self.publish = publish
        scen = parse_scenario({
            "name": mapping.name, "rates": {"loop_hz": mapping.loop_hz},
            "roles": {"k": mapping.k, "cost": mapping.cost, "solver": mapping.solver,
                      "always_active": list(mapping.always_active), "hysteresis": mapping.hysteresis},
            "orgs": [{"name": o} for o in mapping.orgs],
            # positions of fixed nodes are not used by the chain (only heights): placeholders
            "nodes": [({"id": nd.id, "owner": nd.owner, "fixed": True, "position": [0.0, 0.0, nd.height_m]}
                       if nd.fixed else {"id": nd.id, "owner": nd.owner, "start": [0.0, 0.0, 0.0],
                                         "height_m": nd.height_m}) for nd in mapping.nodes],
        }, check_layout=False)
        if variant == "improved":
            cfg = EstimatorConfig(name="improved", description="improved (live)", aggregate="median",
                                  range_bias_m=mapping.range_bias_m, loss="soft_l1", tdoa_loss="soft_l1",
                                  cost=mapping.cost, solver=mapping.solver, hysteresis=mapping.hysteresis)
            if motion_prior_m:
                cfg = replace(cfg, motion_prior_m=float(motion_prior_m))
        elif variant == "paper":
            cfg = EstimatorConfig(name="paper", description="plain (live)", cost=mapping.cost, solver=mapping.solver)
        else:
            raise ValueError(f"unknown variant {variant!r}; choose 'improved' or 'paper'")
        self.chain = UwbChain(scen, cfg)
        self.pipe = Pipeline(scen, [self.chain])
        self.tick = 0
        self.t_first = t_first
        self.results: list[Any] = []
        self._publish_cb = bridge.on_tick(self.ids) if publish else None
        bridge.subscribe_ranges(self.ids, both_orders=True, pattern=_pattern(mapping))

    def poll(self) -> int:
        """Process every tick whose window is complete; returns how many ticks ran."""
        rec = self.bridge.recording(self.keep_s)
        if not rec.ranges:
            return 0
        pairs_needed = {(a, b) for i, a in enumerate(self.ids) for b in self.ids[i + 1:]}
        if self.t_first is None:
            if not pairs_needed <= set(rec.ranges):
                return 0  # wait until every pair has been heard once, as the replay does
            self.t_first = max(float(t[0]) for t, _ in rec.ranges.values())
        newest = max(float(t[-1]) for t, _ in rec.ranges.values())
        ran = 0
        while True:
            t = self.t_first + (self.tick + 1) * self.dt
            if newest < t + self.mapping.max_range_age_s:
                break
            meas = tick_measurements(rec, self.tick, t - self.dt, t, self.chain.next_active, self.ids,
                                     self.mapping.max_range_age_s)
            res = self.pipe.step(self.tick, t, {self.chain.cfg.name: meas}, None)
            self.results.append(res)
            if self._publish_cb is not None:
                self._publish_cb(res, None)
            if self.on_tick is not None:
                self.on_tick(res)
            self.tick += 1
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
    return "/uwb/tof/n_{i}/n_{j}/distance"
