"""Random lock-step waypoints for teams without a scripted route.

Every round, each robot gets a new waypoint drawn uniformly in the area, all
robots at least ``min_separation_m`` apart (rejection sampling: a handful of
robots in ~20 m^2 is accepted within a few draws). With the paper's
lock-step planner (:mod:`uwbledger.sim.robots`) nobody leaves for round
``i + 1`` before all reached round ``i``. Metres, the scenario's world frame.
Deterministic given the seed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from uwbledger.scenario import Scenario, ScenarioError

_KNOWN = {"rounds", "area_m", "min_separation_m"}


def random_lockstep_waypoints(m: int, rounds: int, area_m: tuple[float, float, float, float],
                              rng: np.random.Generator, min_separation_m: float = 0.8,
                              max_tries: int = 10_000) -> np.ndarray:
    """(rounds, m, 2) waypoints (m) in the box ``area_m = (x0, y0, x1, y1)``, robots >= min_separation_m apart."""
    x0, y0, x1, y1 = (float(v) for v in area_m)
    if not (x1 > x0 and y1 > y0) or rounds < 1 or m < 0 or min_separation_m < 0:
        raise ScenarioError(f"random_waypoints: need x1 > x0, y1 > y0, rounds >= 1, min_separation_m >= 0; "
                            f"got area {area_m}, rounds {rounds}, separation {min_separation_m}")
    out = np.empty((rounds, m, 2))
    for r in range(rounds):
        for _ in range(max_tries):
            p = rng.uniform([x0, y0], [x1, y1], (m, 2))
            d = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(m, 1)]
            if m < 2 or d.min() >= min_separation_m:
                break
        else:
            raise ScenarioError(f"random_waypoints: cannot place {m} robots {min_separation_m} m apart in {area_m}")
        out[r] = p
    return out


def with_random_waypoints(scenario: Scenario, seed: int | None = None) -> Scenario:
    """``scenario`` with random lock-step waypoints for its robots listed without waypoints.

    Drawn from ``seed`` (default the scenario's); a scenario without a
    ``[random_waypoints]`` table is returned unchanged.
    """
    spec = scenario.random_waypoints
    if not spec:
        return scenario
    unknown = sorted(set(spec) - _KNOWN)
    if unknown:
        raise ScenarioError(f"random_waypoints: unknown field(s) {unknown}; known: {sorted(_KNOWN)}")
    area = spec.get("area_m")
    if not isinstance(area, (list, tuple)) or len(area) != 4 or not all(isinstance(v, (int, float)) for v in area):
        raise ScenarioError(f"random_waypoints.area_m must be [x0, y0, x1, y1] in metres, got {area!r}")
    rounds = spec.get("rounds", 20)
    sep = spec.get("min_separation_m", 0.8)
    if not isinstance(rounds, int) or isinstance(rounds, bool) or not isinstance(sep, (int, float)):
        raise ScenarioError(f"random_waypoints: rounds must be an integer and min_separation_m a number, "
                            f"got {rounds!r}, {sep!r}")
    movers = [a for a, nd in enumerate(scenario.nodes) if not nd.fixed and not nd.waypoints]
    rng = np.random.default_rng(np.random.SeedSequence([int(scenario.seed if seed is None else seed) & 0xFFFFFFFF,
                                                        0x57A7]))
    wps = random_lockstep_waypoints(len(movers), int(rounds), tuple(area), rng, float(sep))  # type: ignore[arg-type]
    nodes = list(scenario.nodes)
    for q, a in enumerate(movers):
        nodes[a] = replace(nodes[a], waypoints=tuple((float(x), float(y)) for x, y in wps[:, q]))
    return replace(scenario, nodes=tuple(nodes))
