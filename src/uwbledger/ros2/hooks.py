"""Per-tick hook into ``uwbledger run`` without changing the pipeline's code.

Coordination note for the Pipeline engineer: ``run_experiment`` has no
per-tick callback, so :func:`tick_hook` wraps the
:class:`~uwbledger.pipeline.loop.Pipeline` class that ``uwbledger.pipeline.run``
uses, for the duration of a ``with`` block only. ``Pipeline.step(tick, t,
measurements, truth)`` is the documented seam. Should ``run_experiment`` gain
an ``on_tick(result, truth)`` parameter, pass the callbacks there instead.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, Iterator

TickCallback = Callable[[Any, Any], None]  #: cb(TickResult, truth (n, 3) metres or None)


@contextlib.contextmanager
def tick_hook(*callbacks: TickCallback, on_measurements: Callable[[Any], None] | None = None) -> Iterator[None]:
    """While in the block, every ``Pipeline.step`` of ``run_experiment`` also calls ``cb(result, truth)``.

    ``on_measurements(m)`` receives the primary chain's
    :class:`~uwbledger.sim.measurements.TickMeasurements` of each tick.
    """
    import uwbledger.pipeline.run as run_mod

    base = run_mod.Pipeline

    class _HookedPipeline(base):  # type: ignore[misc, valid-type]
        def step(self, tick, t, measurements, truth=None):  # noqa: ANN001
            res = super().step(tick, t, measurements, truth)
            if on_measurements is not None:
                on_measurements(measurements[self.chains[0].cfg.name])
            for cb in callbacks:
                cb(res, truth)
            return res

    run_mod.Pipeline = _HookedPipeline
    try:
        yield
    finally:
        run_mod.Pipeline = base


def realtime_pacer(speed: float = 1.0) -> TickCallback:
    """A tick callback that sleeps so the run's clock (``result.t``, seconds) advances at ``speed`` x wall time.

    A simulated run computes far faster than real time; a live viewer wants
    the ticks at the loop rate (5 Hz at ``speed=1``).
    """
    import time

    if not (speed > 0):
        raise ValueError(f"speed must be positive, got {speed!r}")
    state: dict[str, float] = {}

    def cb(result: Any, truth: Any = None) -> None:
        now = time.monotonic()
        if not state:
            state["wall0"], state["t0"] = now, float(result.t)
            return
        delay = (float(result.t) - state["t0"]) / speed - (now - state["wall0"])
        if delay > 0:
            time.sleep(delay)
    return cb


class RangeCapture:
    """Collects the ToF ranges of the primary chain during a run, for the MCAP / bag export.

    Use as ``tick_hook(on_measurements=capture)``; :meth:`recording` returns
    them as a :class:`uwbledger.io.bags.Recording` (seconds since the run's
    start, metres; pairs ``i < j``).
    """

    def __init__(self) -> None:
        self._t: list[Any] = []
        self._i: list[Any] = []
        self._j: list[Any] = []
        self._r: list[Any] = []

    def __call__(self, m: Any) -> None:
        self._t.append(m.tof_t)
        self._i.append(m.tof_i)
        self._j.append(m.tof_j)
        self._r.append(m.tof_range)

    def recording(self):
        import numpy as np

        from uwbledger.io.bags import Recording

        if not self._t:
            return Recording("run", {}, {})
        t, i, j, r = (np.concatenate(x) for x in (self._t, self._i, self._j, self._r))
        ok = np.isfinite(r)
        lo, hi = np.minimum(i, j)[ok], np.maximum(i, j)[ok]
        t, r = t[ok], r[ok]
        out = {}
        for a, b in sorted(set(zip(lo.tolist(), hi.tolist()))):
            sel = (lo == a) & (hi == b)
            order = np.argsort(t[sel], kind="stable")
            out[(int(a), int(b))] = (t[sel][order], r[sel][order])
        return Recording("run", out, {})
