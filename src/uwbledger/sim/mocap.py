"""Motion-capture ground truth: the trajectory sampled at ``mocap_hz`` with millimetre noise.

Positions in metres, world frame (= relative UWB frame: node 1 at the origin,
node 2 on +x). The noise is zero-mean Gaussian per axis, ``noise_std_m``
(default 1 mm, the order of an OptiTrack system's jitter).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uwbledger.sim.robots import Trajectory

DEFAULT_MOCAP_NOISE_M = 0.001


@dataclass(frozen=True)
class MocapStream:
    """Ground truth samples: ``pos[s, i]`` of node ``i`` at ``t[s]`` (s), metres."""

    t: np.ndarray  #: (S,) seconds
    pos: np.ndarray  #: (S, n, 3) metres, noisy
    rate_hz: float
    noise_std_m: float

    def nearest(self, time_s: float) -> np.ndarray:
        """The latest sample at or before ``time_s`` (n, 3) -- what a subscriber holds at that instant."""
        s = int(np.searchsorted(self.t, time_s + 1e-9, side="right") - 1)
        return self.pos[max(s, 0)]


def sample_mocap(traj: Trajectory, rate_hz: float, rng: np.random.Generator,
                 noise_std_m: float = DEFAULT_MOCAP_NOISE_M) -> MocapStream:
    """Sample ``traj`` at ``rate_hz`` (Hz) and add per-axis Gaussian noise of ``noise_std_m`` (m)."""
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"mocap rate_hz must be positive, got {rate_hz!r}")
    if not (np.isfinite(noise_std_m) and noise_std_m >= 0):
        raise ValueError(f"mocap noise_std_m must be >= 0, got {noise_std_m!r}")
    t_end = traj.t[-1]
    t = np.arange(int(np.floor(t_end * rate_hz + 1e-9)) + 1) / rate_hz
    truth = traj.at(t)
    noisy = truth + rng.normal(0.0, noise_std_m, truth.shape) if noise_std_m > 0 else truth.copy()
    return MocapStream(t=t, pos=noisy, rate_hz=float(rate_hz), noise_std_m=float(noise_std_m))
