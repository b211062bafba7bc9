"""uwbledger.session -- the one tick loop that drives simulation, replay and live ranges.

* :func:`~uwbledger.session.loop.run_session`, :class:`~uwbledger.session.loop.Session`:
  a :class:`~uwbledger.session.loop.Source` 's measurements through the UWB chains
  (and the ledger), each tick handed to every :class:`~uwbledger.session.loop.Sink`;
* sources: :class:`~uwbledger.session.simulated.SimulatedSource`,
  :class:`~uwbledger.session.replay.RecordedSource`, :class:`~uwbledger.session.live.LiveSource`;
* sinks: :mod:`uwbledger.session.sinks` (results → report, progress, pacing, range capture),
  :class:`uwbledger.ros2.foxglove_live.LiveViewSink`, :class:`uwbledger.ros2.bridge.BridgeSink`;
* whole sessions with their outputs: :func:`~uwbledger.session.simulated.run_experiment`
  (``uwbledger run``), :func:`~uwbledger.session.replay.replay` (``uwbledger replay``),
  :class:`~uwbledger.session.live.LiveLoop` (``uwbledger ros2 live``).
"""
