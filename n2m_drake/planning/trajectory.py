"""Time parameterization of a planned base path within velocity and acceleration limits.

A path is a sequence of SE(2) waypoints [x, y, θ]. It becomes a list of straight motions
(``Motion``), each executed from rest to rest with a trapezoidal (or triangular) profile of
its path parameter s ∈ [0, 1], so every motion starts and ends at zero velocity and no limit
is exceeded anywhere:

- holonomic: one motion per path segment, x, y and θ interpolated together; the profile is
  scaled so that |ẋy| ≤ v_max, |θ̇| ≤ ω_max, |ẍy| ≤ a_max and |θ̈| ≤ α_max;
- differential (turn–drive–turn): per segment, a turn in place to the segment's heading, a
  straight drive along it, and a turn to the next waypoint's yaw — exactly the motions the
  planner's differential motion validator checked (``planning.ompl_planner``).

Yaws are unwrapped along the path, each turn takes the short way round.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from n2m_drake.control.base import wrap_angle

# Translations shorter than this are treated as pure turns (no drive, no heading).
MIN_DRIVE_M = 1e-4


@dataclass(frozen=True)
class Limits:
    """Base limits: speeds (m/s, rad/s) and accelerations (m/s², rad/s²)."""

    max_speed_mps: float
    max_yaw_rate_radps: float
    max_accel_mps2: float
    max_yaw_accel_radps2: float


@dataclass(frozen=True)
class Motion:
    """A straight SE(2) motion q0 → q1 (θ unwrapped) from rest to rest in `duration_s`.

    The path parameter s(t) accelerates at `accel` (1/s²) up to `peak_rate` (1/s), cruises,
    and decelerates; `ramp_s` is the duration of each ramp.
    """

    q0: np.ndarray
    q1: np.ndarray
    duration_s: float
    peak_rate: float
    accel: float
    ramp_s: float

    def s(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, ṡ) at times t ∈ [0, duration] after the motion's start."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration_s)
        a, v, ta, T = self.accel, self.peak_rate, self.ramp_s, self.duration_s
        s_ramp = 0.5 * a * ta**2
        up = t < ta
        down = t > T - ta
        s = np.where(up, 0.5 * a * t**2, s_ramp + v * (t - ta))
        rate = np.where(up, a * t, v)
        td = T - t
        s = np.where(down, 1.0 - 0.5 * a * td**2, s)
        rate = np.where(down, a * td, rate)
        return np.clip(s, 0.0, 1.0), rate


def rest_to_rest(q0, q1, limits: Limits) -> Motion:
    """The fastest rest-to-rest trapezoidal motion q0 → q1 (straight in x, y, θ)."""
    q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
    d_xy = float(np.hypot(*(q1[:2] - q0[:2])))
    d_th = abs(float(q1[2] - q0[2]))
    # Limits on ṡ and s̈ from each axis group (an axis that does not move imposes none).
    rate = min(
        limits.max_speed_mps / d_xy if d_xy > 0 else math.inf,
        limits.max_yaw_rate_radps / d_th if d_th > 0 else math.inf,
    )
    accel = min(
        limits.max_accel_mps2 / d_xy if d_xy > 0 else math.inf,
        limits.max_yaw_accel_radps2 / d_th if d_th > 0 else math.inf,
    )
    if not math.isfinite(rate):  # q0 == q1
        return Motion(q0, q1, 0.0, 0.0, 0.0, 0.0)
    ramp = rate / accel
    if rate * ramp >= 1.0:  # triangular: the peak rate is never reached
        ramp = math.sqrt(1.0 / accel)
        rate = accel * ramp
        duration = 2.0 * ramp
    else:
        duration = 2.0 * ramp + (1.0 - rate * ramp) / rate
    return Motion(q0, q1, duration, rate, accel, ramp)


def unwrap_path(path: np.ndarray) -> np.ndarray:
    """The path with θ unwrapped so that each step turns the short way (< π)."""
    q = np.array(path, dtype=float).reshape(-1, 3)
    for i in range(1, len(q)):
        q[i, 2] = q[i - 1, 2] + wrap_angle(q[i, 2] - q[i - 1, 2])
    return q


def turn_drive_turn(q0, q1) -> list[np.ndarray]:
    """Waypoints of the differential-drive motion q0 → q1: turn to the heading, drive, turn
    to q1's yaw (a pure turn when the positions coincide). θ unwrapped (short turns)."""
    q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
    d = q1[:2] - q0[:2]
    if np.hypot(*d) < MIN_DRIVE_M:
        return [q0, np.array([q0[0], q0[1], q0[2] + wrap_angle(q1[2] - q0[2])])]
    heading = q0[2] + wrap_angle(math.atan2(d[1], d[0]) - q0[2])
    a = np.array([q0[0], q0[1], heading])
    b = np.array([q1[0], q1[1], heading])
    c = np.array([q1[0], q1[1], heading + wrap_angle(q1[2] - heading)])
    return [q0, a, b, c]


class BaseTrajectory:
    """A time-parameterized base path: `value(t)` [x, y, θ] (θ unwrapped), `rate(t)`."""

    def __init__(self, motions: list[Motion]):
        self.motions = [m for m in motions if m.duration_s > 0] or motions[:1]
        self._starts = np.concatenate([[0.0], np.cumsum([m.duration_s for m in self.motions])])

    @property
    def duration_s(self) -> float:
        return float(self._starts[-1])

    @property
    def start(self) -> np.ndarray:
        return self.motions[0].q0.copy()

    @property
    def end(self) -> np.ndarray:
        return self.motions[-1].q1.copy()

    def _eval(self, t) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.clip(np.searchsorted(self._starts, t, side="right") - 1, 0, len(self.motions) - 1)
        q = np.empty((len(t), 3))
        qd = np.empty((len(t), 3))
        for i in np.unique(k):
            m = self.motions[i]
            sel = k == i
            s, rate = m.s(t[sel] - self._starts[i])
            q[sel] = m.q0 + s[:, None] * (m.q1 - m.q0)
            qd[sel] = rate[:, None] * (m.q1 - m.q0)
        return q, qd

    def value(self, t):
        """[x, y, θ] at time t (scalar → (3,), array → (N, 3)); held at the ends."""
        q, _ = self._eval(t)
        return q[0] if np.ndim(t) == 0 else q

    def rate(self, t):
        """[ẋ, ẏ, θ̇] at time t (zero before the start and after the end)."""
        _, qd = self._eval(t)
        return qd[0] if np.ndim(t) == 0 else qd


def time_parameterize(path: np.ndarray, limits: Limits, drive: str = "holonomic") -> BaseTrajectory:
    """A `BaseTrajectory` through the waypoints of `path` (N ≥ 1, 3) within `limits`."""
    q = unwrap_path(path)
    if drive == "holonomic":
        legs = [(q[i], q[i + 1]) for i in range(len(q) - 1)]
    elif drive == "differential":
        legs, current = [], q[0]
        for i in range(1, len(q)):
            w = turn_drive_turn(current, q[i])
            legs += [(w[j], w[j + 1]) for j in range(len(w) - 1)]
            current = w[-1]
    else:
        raise ValueError(f"unknown drive {drive!r} (holonomic or differential)")
    if not legs:
        legs = [(q[0], q[0])]
    return BaseTrajectory([rest_to_rest(a, b, limits) for a, b in legs])
