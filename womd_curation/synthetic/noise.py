"""Tracking noise on every written state (position, heading, velocity) of a synthetic track.

The model, fitted to the real WOMD samples through the realism statistics
(`womd_curation.realism`: the residual from a centred cubic Savitzky-Golay fit over 11 steps):

- each error channel is AR(1) over the 0.1 s steps, e[t] = phi e[t-1] + sqrt(1 - phi^2) w[t]
  (w white, unit variance; stationary from the first step), scaled by a per-channel sigma;
- position errors lie in the track's frame, mostly along the direction of travel (real
  residuals: 0.010 m along, 0.003 m across at the median moving vehicle); phi = 0.4 gives
  the real residuals' lag-1 autocorrelation (-0.07) and a residual RMS of 0.74 sigma;
- every track has its own noise level, log-normal (the real residual RMS is 0.010 m at p50,
  0.019 m at p90 over moving vehicles; 0.45 log-sd with 4 % of tracks at 2.5-5x);
- velocity errors (real: the logged velocity differs from the positions' derivative by
  0.16 m/s RMS) are smoother (phi 0.7), along and across travel, a fifth as large while
  standing; heading errors are small (real vehicle headings are smooth: 0.001 rad residual);
- the SDC (localisation, not tracking) carries a tenth of the position noise and little
  velocity / heading noise (real SDC residuals: 0.0014 m).

Every value comes from basic IEEE operations (numpy elementwise +, *, sqrt and `.fmath`), so
the bytes do not depend on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from womd_curation.synthetic import fmath as fm

PEDESTRIAN, CYCLIST = 2, 3


@dataclass(frozen=True)
class TrackingNoise:
    """Noise sigmas (per channel, the median track) and correlations; SI units."""

    along_m: float = 0.0135
    across_m: float = 0.0034
    phi_pos: float = 0.4
    level_log_sd: float = 0.45
    outlier_share: float = 0.04
    outlier_gain: tuple[float, float] = (2.5, 5.0)
    vel_along: float = 0.14
    vel_across: float = 0.06
    phi_vel: float = 0.7
    standing_vel_gain: float = 0.2
    heading_rad: float = 0.0015
    phi_heading: float = 0.6
    pedestrian_gain: float = 2.5  # pedestrians' and cyclists' positions: less stable boxes
    pedestrian_vel_gain: float = 0.4  # ... and their (slower) velocities, one level for all
    pedestrian_heading_rad: float = 0.06
    sdc_gain: float = 0.08
    sdc_vel_gain: float = 0.05


NOISE = TrackingNoise()


def ar1(rng: np.random.Generator, shape: tuple[int, ...], phi: np.ndarray) -> np.ndarray:
    """Unit-variance stationary AR(1) series along the last axis, shape (..., steps); phi
    broadcasts against shape[:-1]."""
    w = rng.standard_normal((shape[-1],) + tuple(shape[:-1]))  # time first: contiguous steps
    phi = np.broadcast_to(np.asarray(phi, dtype=float), shape[:-1])
    out = np.sqrt(1.0 - phi * phi) * w
    out[0] = w[0]
    for t in range(1, len(w)):
        out[t] += phi * out[t - 1]
    return np.moveaxis(out, 0, -1)


def add_tracking_noise(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, heading: np.ndarray,
                       speed: np.ndarray, object_type: np.ndarray, sdc: int,
                       noise: TrackingNoise = NOISE
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noisy x, y, heading, velocity_x, velocity_y (n, steps) of tracks whose true state is
    x, y, heading (direction of travel) and speed (n, steps); row `sdc` is the SDC."""
    n, steps = x.shape
    level = fm.exp(noise.level_log_sd * rng.standard_normal(n))
    out = rng.random(n) < noise.outlier_share
    level = np.where(out, level * rng.uniform(*noise.outlier_gain, n), level)
    soft = (object_type == PEDESTRIAN) | (object_type == CYCLIST)
    pos_level = np.where(soft, level * noise.pedestrian_gain, level)
    vel_level = np.where(soft, noise.pedestrian_vel_gain, level)
    hd_sigma = np.where(object_type == PEDESTRIAN, noise.pedestrian_heading_rad, noise.heading_rad)
    pos_level[sdc] = noise.sdc_gain
    vel_level[sdc] = noise.sdc_vel_gain
    hd_sigma[sdc] = noise.heading_rad * noise.sdc_gain
    phi = np.array([noise.phi_pos, noise.phi_pos, noise.phi_vel, noise.phi_vel, noise.phi_heading])
    e = ar1(rng, (5, n, steps), phi[:, None])  # along, across, velocity along, across, heading
    ev, eh = e[2:4], e[4]
    s, c = fm.sincos(heading)
    along = e[0] * (noise.along_m * pos_level)[:, None]
    across = e[1] * (noise.across_m * pos_level)[:, None]
    gain = vel_level[:, None] * np.where(speed > 0.2, 1.0, noise.standing_vel_gain)
    v_along = speed + ev[0] * noise.vel_along * gain
    v_across = ev[1] * noise.vel_across * gain
    return (x + (c * along - s * across), y + (s * along + c * across),
            heading + eh * hd_sigma[:, None],
            c * v_along - s * v_across, s * v_along + c * v_across)
