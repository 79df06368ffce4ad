"""Rosette trajectory: straight passes through the tag joined by U-turns at the petal tips.

Construction (all steps smooth, so the IMU derived from it is consistent):
1. polyline O -> B0 -> A1 -> B1 -> ... -> An -> O, pass j along direction
   phi_j = j (pi + pi/lines): consecutive passes are pi/lines apart, so the 2*lines half
   passes are evenly spaced (the geometry of the rose r = R cos(k theta));
2. resampled every 1 cm and Gaussian-smoothed along arc length (rounds the tips);
3. speed v(s) = min(cruise, yaw_rate_max / curvature), Gaussian-smoothed, ramped at the ends;
   time t(s) = integral ds / v;
4. positions sampled at 10 Hz in time, z = low-passed seafloor height + altitude, and
   interpolated by a quintic spline (C4: position, velocity, acceleration all smooth).
Heading = direction of the horizontal velocity through the water (= over ground in still water;
with a current the vehicle crabs); roll and pitch are slow sinusoids.
Body frame: x forward, y left, z up; R_world_body = Rz(yaw) Ry(pitch) Rx(roll).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline, make_interp_spline
from scipy.ndimage import gaussian_filter1d, minimum_filter1d

from .config import TrajectoryConfig
from .geometry import euler_zyx_rates_to_body_omega, euler_zyx_to_matrix
from .scene import Scene, sample_height

_DS = 0.01  # [m] arc-length resampling step
_KNOT_HZ = 10.0  # [Hz] spline knot rate in time


@dataclass(frozen=True)
class WaterCurrent:
    """Slowly varying horizontal current [m/s] in world x, y (config: WaterConfig.current_*):
    c_i(t) = mean_i + A sin(2 pi t / P_i + phase_i), P_x = period, P_y = 1.31 period."""

    mean_mps: np.ndarray  # [2] m/s
    amplitude_mps: float  # A [m/s]
    period_s: np.ndarray  # [2] s
    phase: np.ndarray  # [2] rad

    @classmethod
    def from_config(cls, water, rng: np.random.Generator) -> "WaterCurrent | None":
        """None for still water (every field 0): the survey is then exactly the no-current one."""
        mean = np.asarray(water.current_mps, np.float64)
        if not mean.any() and water.current_variation_mps == 0:
            return None
        return cls(mean, float(water.current_variation_mps), water.current_period_s * np.array([1.0, 1.31]),
                   rng.uniform(0, 2 * np.pi, 2))

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """[T, 3] m/s (z = 0)."""
        w = 2 * np.pi / self.period_s
        c = self.mean_mps + self.amplitude_mps * np.sin(np.multiply.outer(t, w) + self.phase)
        return np.column_stack([c, np.zeros(len(t))])

    @property
    def max_speed_mps(self) -> float:
        """Upper bound of |c(t)| [m/s]."""
        return float(np.linalg.norm(np.abs(self.mean_mps) + self.amplitude_mps))

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        """[T, 3] m/s², d/dt of :meth:`velocity`."""
        w = 2 * np.pi / self.period_s
        a = self.amplitude_mps * w * np.cos(np.multiply.outer(t, w) + self.phase)
        return np.column_stack([a, np.zeros(len(t))])


@dataclass(frozen=True)
class BodyState:
    """True body motion at T instants (world = tag frame, z up)."""

    t: np.ndarray  # [T] s since survey start
    p: np.ndarray  # [T, 3] m body origin in world
    v: np.ndarray  # [T, 3] m/s world velocity
    a: np.ndarray  # [T, 3] m/s² world acceleration
    R_wb: np.ndarray  # [T, 3, 3] R_world_body
    omega_b: np.ndarray  # [T, 3] rad/s body angular velocity (in body frame)
    alpha_b: np.ndarray  # [T, 3] rad/s² body angular acceleration (in body frame)


def rosette_polyline(cfg: TrajectoryConfig, radius_m: float) -> np.ndarray:
    """Vertices [V, 2] of the rosette polyline (m)."""
    delta = np.pi / cfg.lines
    n = cfg.n_lines
    phi = np.arange(n + 1) * (np.pi + delta)
    u = lambda a: np.array([np.cos(a), np.sin(a)])
    pts = [np.zeros(2), radius_m * u(phi[0])]
    for j in range(1, n):
        pts += [radius_m * u(phi[j] + np.pi), radius_m * u(phi[j])]
    pts += [radius_m * u(phi[n] + np.pi), np.zeros(2)]
    return np.array(pts)


def _resample(poly: np.ndarray, ds: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    sq = np.arange(0, s[-1], ds)
    return np.stack([np.interp(sq, s, poly[:, 0]), np.interp(sq, s, poly[:, 1])], axis=1)


class Trajectory:
    """A smooth rosette over [0, duration_s]; ``sample(t)`` gives the true body state."""

    def __init__(self, cfg: TrajectoryConfig, scene: Scene, rng: np.random.Generator,
                 current: WaterCurrent | None = None):
        self.cfg = cfg
        self.current = current  # None = still water: heading = course over ground
        sig = cfg.corner_smoothing_m
        poly = rosette_polyline(cfg, cfg.radius_m + 0.6 * sig)  # tips lose ~0.6 sigma to smoothing
        dense = _resample(poly, _DS)
        xy = gaussian_filter1d(dense, sig / _DS, axis=0, mode="nearest")
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0], np.cumsum(seg)])
        keep = np.concatenate([[True], seg > 1e-9])
        s, xy = s[keep], xy[keep]
        self.path_length_m = float(s[-1])
        geo = CubicSpline(s, xy, axis=0)
        d1, d2 = geo(s, 1), geo(s, 2)
        kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-12)
        v = np.minimum(cfg.speed_mps, cfg.max_yaw_rate_radps / np.maximum(kappa, 1e-6))
        # erode then smooth: the smoothed profile stays below the yaw-rate cap
        v = gaussian_filter1d(minimum_filter1d(v, int(0.8 / _DS) | 1, mode="nearest"), 0.15 / _DS, mode="nearest")
        ramp_m = min(1.0, s[-1] / 4)
        lo = cfg.min_speed_mps / cfg.speed_mps
        ramp = lo + (1 - lo) * np.minimum(_smooth01(s / ramp_m), _smooth01((s[-1] - s) / ramp_m))
        v = np.maximum(v * ramp, cfg.min_speed_mps)
        t_of_s = np.concatenate([[0], np.cumsum(np.diff(s) * 0.5 * (1 / v[1:] + 1 / v[:-1]))])
        self.duration_s = float(t_of_s[-1])

        tk = np.arange(0.0, self.duration_s, 1 / _KNOT_HZ)
        tk = np.append(tk, self.duration_s) if self.duration_s - tk[-1] > 0.5 / _KNOT_HZ else np.append(tk[:-1], self.duration_s)
        sk = np.interp(tk, t_of_s, s)
        xyk = geo(sk)
        floor = sample_height(scene, xyk[:, 0], xyk[:, 1])
        zk = gaussian_filter1d(floor, cfg.terrain_follow_s * _KNOT_HZ, mode="nearest") + cfg.altitude_m
        self._pos = make_interp_spline(tk, np.column_stack([xyk, zk]), k=5)
        self._vel = self._pos.derivative(1)
        self._acc = self._pos.derivative(2)
        self._ph = rng.uniform(0, 2 * np.pi, size=2)
        self._polyline = poly
        # Below ~crab_speed the heading controller holds the course instead of crabbing (the start and end
        # ramps are slower than a typical current). u = v - w c never vanishes with crab_speed > 0.57 |c|max:
        # |v| = w |c| needs |v|^4 - |c||v|^3 + crab_speed^4 = 0, whose minimum over |v| is crab_speed^4 - (27/256)|c|^4.
        self._crab_speed = 0.7 * current.max_speed_mps if current is not None else 0.0
        if current is not None:  # heading from the velocity through the water: it must not vanish
            tc = np.linspace(0.0, self.duration_s, int(self.duration_s * 20) + 2)
            vw = np.linalg.norm(self._through_water(tc, self._vel(tc), self._acc(tc))[0][:, :2], axis=1)
            if vw.min() < 0.01:
                from storage.errors import SimulationError

                raise SimulationError(
                    f"water current: the vehicle's speed through the water drops to {vw.min():.3f} m/s at "
                    f"t = {tc[np.argmin(vw)]:.1f} s (heading undefined; need >= 0.01 m/s): lower "
                    "water.current_mps / water.current_variation_mps or raise trajectory.min_speed_mps")

    def _euler(self, t: np.ndarray):
        """Roll, pitch [T] rad and their rates (slow sinusoids, Fossen-style hover motion)."""
        A = np.deg2rad(self.cfg.roll_pitch_amplitude_deg)
        w1 = 2 * np.pi / self.cfg.roll_pitch_period_s
        w2 = w1 / 1.37
        roll = A * np.sin(w1 * t + self._ph[0])
        pitch = 0.7 * A * np.sin(w2 * t + self._ph[1])
        return roll, pitch, A * w1 * np.cos(w1 * t + self._ph[0]), 0.7 * A * w2 * np.cos(w2 * t + self._ph[1])

    def _through_water(self, t: np.ndarray, v: np.ndarray, a: np.ndarray):
        """The velocity the nose points along, u = v - w c, and du/dt [T, 3]: the velocity through the
        water (w = 1) at cruise, the course over ground (w -> 0) when slow: w = s^4 / (s^4 + s0^4) of the
        horizontal ground speed s, s0 = ``_crab_speed``; dw/dt = 4 s0^4 s^2 (v . a) / (s^4 + s0^4)^2."""
        c, dc = self.current.velocity(t), self.current.acceleration(t)
        s2 = v[:, 0] ** 2 + v[:, 1] ** 2
        s04 = self._crab_speed ** 4
        w = s2 * s2 / (s2 * s2 + s04)
        dw = 4 * s04 * s2 * (v[:, 0] * a[:, 0] + v[:, 1] * a[:, 1]) / (s2 * s2 + s04) ** 2
        return v - w[:, None] * c, a - dw[:, None] * c - w[:, None] * dc

    def _attitude(self, t: np.ndarray):
        v, a = self._vel(t), self._acc(t)
        if self.current is not None:  # nose into the relative flow: crab angle against a cross-current
            v, a = self._through_water(t, v, a)
        yaw = np.arctan2(v[:, 1], v[:, 0])
        yaw_dot = (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / (v[:, 0] ** 2 + v[:, 1] ** 2)  # d/dt atan2(vy, vx)
        roll, pitch, roll_dot, pitch_dot = self._euler(t)
        R = euler_zyx_to_matrix(yaw, pitch, roll)
        w = euler_zyx_rates_to_body_omega(pitch, roll, yaw_dot, pitch_dot, roll_dot)
        return R, w

    def sample(self, t) -> BodyState:
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), 0.0, self.duration_s)
        R, w = self._attitude(t)
        h = 1e-3
        _, wp = self._attitude(np.clip(t + h, 0, self.duration_s))
        _, wm = self._attitude(np.clip(t - h, 0, self.duration_s))
        dt = np.clip(t + h, 0, self.duration_s) - np.clip(t - h, 0, self.duration_s)
        alpha = (wp - wm) / dt[:, None]  # central difference of omega_b (= body-frame angular acceleration)
        return BodyState(t, self._pos(t), self._vel(t), self._acc(t), R, w, alpha)


def _smooth01(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    return x * x * (3 - 2 * x)
