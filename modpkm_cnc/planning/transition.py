"""Rest-to-rest moves in joint space between two actuator positions.

A tool length change (G43 H, G43.1, G49) moves nothing: as in LinuxCNC the programmed tip shifts by the
change of offset along Z, where the spindle is, and the next run starts there. With the tool tilted the
new tool's tip lies along the tool axis instead, so the actuators must move to the run's start: a
synchronised straight line in joint space before the run (every actuator starts and stops together),
so the stream never jumps. The line's profile is
a trapezoid of the normalised progress σ ∈ [0, 1], scaled so that no actuator exceeds its (derated)
velocity or acceleration limit; the poses along it are checked like any planned pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from modpkm_cnc.errors import KinematicsError, PlanningError

if TYPE_CHECKING:
    from modpkm_cnc.kinematics import Machine

_CHECK_POINTS = 65  # poses checked along the line; the line is short (a tool offset) and smooth


@dataclass(frozen=True)
class JointMove:
    """A synchronised rest-to-rest line from ``q0`` to ``q1`` (mm): progress σ accelerates at ``acc``
    (1/s²) up to ``vel`` (1/s), cruises, and brakes; ``t_acc`` and ``duration`` in s."""

    q0: np.ndarray
    q1: np.ndarray
    vel: float
    acc: float
    t_acc: float
    duration: float

    def progress(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """σ, σ̇, σ̈ at times ``tau`` (s) since the start of the move, clipped to [0, duration]."""
        tau = np.clip(tau, 0.0, self.duration)
        a, v, ta, big_t = self.acc, self.vel, self.t_acc, self.duration
        rising, falling = tau < ta, tau > big_t - ta
        back = big_t - tau
        sigma = np.where(rising, 0.5 * a * tau**2,
                         np.where(falling, 1.0 - 0.5 * a * back**2, 0.5 * a * ta**2 + v * (tau - ta)))
        rate = np.where(rising, a * tau, np.where(falling, a * back, v))
        accel = np.where(rising, a, np.where(falling, -a, 0.0))
        return sigma, rate, accel


def joint_move(q0: np.ndarray, q1: np.ndarray, vmax: np.ndarray, amax: np.ndarray) -> JointMove:
    """The time-optimal synchronised line from ``q0`` to ``q1`` under ``vmax`` (mm/s), ``amax`` (mm/s²)."""
    d = np.abs(np.asarray(q1, float) - np.asarray(q0, float))
    moving = d > 0.0
    if not moving.any():
        return JointMove(np.asarray(q0, float), np.asarray(q1, float), 0.0, 0.0, 0.0, 0.0)
    vel = float(np.min(vmax[moving] / d[moving]))
    acc = float(np.min(amax[moving] / d[moving]))
    if vel * vel >= acc:  # triangle: the limit speed is never reached over a unit distance
        t_acc = float(np.sqrt(1.0 / acc))
        vel, duration = acc * t_acc, 2.0 * t_acc
    else:
        t_acc = vel / acc
        duration = 1.0 / vel + t_acc
    return JointMove(np.asarray(q0, float), np.asarray(q1, float), vel, acc, t_acc, duration)


def check_joint_move(machine: Machine, move: JointMove, seed: np.ndarray, *, file: str, line: int) -> None:
    """Raise :class:`PlanningError` naming ``file:line`` if a pose along the line is not admissible."""
    sigma = np.linspace(0.0, 1.0, _CHECK_POINTS)[:, None]
    q = move.q0 + sigma * (move.q1 - move.q0)
    try:
        poses = machine.forward(q, seed=seed)
        machine.check(poses)
    except KinematicsError as exc:
        raise PlanningError(f"moving the actuators to the new tool length: {exc}",
                            file=file, line=line) from exc


def sample_joint_move(
    move: JointMove, rate: float, t0: float
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Servo ticks inside [t0, t0 + duration]: ``(k0, t, q, qd, qdd)`` on the global clock."""
    k0 = int(np.ceil(t0 * rate - 1e-9))
    k1 = int(np.floor((t0 + move.duration) * rate + 1e-9))
    t = np.arange(k0, k1 + 1) / rate
    sigma, rate_s, acc_s = move.progress(t - t0)
    delta = move.q1 - move.q0
    return k0, t, move.q0 + sigma[:, None] * delta, rate_s[:, None] * delta, acc_s[:, None] * delta
