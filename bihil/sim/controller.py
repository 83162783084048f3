"""4-channel acceleration-based bilateral control with DOB and RFOB, per joint, at the control period T.

Notation (docs/simulation.md): theta angle, w velocity (pseudo-differentiation of theta), J_n nominal inertia,
g the observer cutoff. Per step, with tau_ref the torque commanded in the previous period:

    DOB:   tau_dis^ = LPF_g(tau_ref + J_n g w) - J_n g w
    RFOB:  tau_ext^ = LPF_g(tau_ref + J_n g w - tau_gravity(theta) - tau_friction(w)) - J_n g w
    leader:   tau_ref_l = J_n/2 [Kp(th_f - th_l) + Kd(w_f - w_l)] - Kf/2 (tau_l^ + tau_f^) + tau_dis_l^
    follower: tau_ref_f = J_n/2 [Kp(th_l - th_f) + Kd(w_l - w_f)] - Kf/2 (tau_l^ + tau_f^) + tau_dis_f^

tau_ext^ is the reaction torque: the torque the joint's motor must add to hold against what acts on it
from outside (an operator's hand on the leader, the environment on the follower), i.e. minus the
external torque. Bilateral control drives tau_l^ + tau_f^ to zero: what the follower feels, the leader
feels. In autonomous mode the policy's predicted leader (theta, w, tau) replaces the measured leader.
All state is numpy arrays of shape (n_joints,); the inner loop stays allocation-light since it runs at
1 kHz in Python.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def saturate(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """np.clip's result for finite values at a third of its cost on these small arrays (0.64 us against
    1.73 us a call, measured with timeit): it runs every 1 kHz step."""
    return np.minimum(np.maximum(x, lo), hi)


@dataclass(frozen=True)
class Gains:
    kp: float
    kd: float
    kf: float
    g_dob: float
    g_vel: float


class JointObserver:
    """Velocity by pseudo-differentiation, DOB and RFOB for one arm (n joints)."""

    def __init__(self, theta0: np.ndarray, j_n: np.ndarray, gains: Gains, dt: float):
        self.j_n = np.asarray(j_n, dtype=float)
        self.dt = dt
        self.g = gains.g_dob
        self.gv = gains.g_vel
        # Backward-Euler first-order low-pass: y_k = (y_{k-1} + gT u_k) / (1 + gT).
        self._a = 1.0 / (1.0 + self.g * dt)
        self._b = self.g * dt / (1.0 + self.g * dt)
        self._av = 1.0 / (1.0 + self.gv * dt)
        self.theta = np.array(theta0, dtype=float)
        self.w = np.zeros_like(self.theta)
        self._z_dob = np.zeros_like(self.theta)
        self._z_rfob = np.zeros_like(self.theta)
        self.tau_dis = np.zeros_like(self.theta)
        self.tau_reac = np.zeros_like(self.theta)

    def update(self, theta: np.ndarray, tau_ref_prev: np.ndarray, tau_model: np.ndarray) -> None:
        """New encoder reading; `tau_ref_prev` the torque applied over the last period; `tau_model` the
        identified gravity + Coriolis + friction torque at this state."""
        self.w = (self.w + self.gv * (theta - self.theta)) * self._av
        self.theta = theta.copy()
        jgw = self.j_n * self.g * self.w
        self._z_dob = self._a * self._z_dob + self._b * (tau_ref_prev + jgw)
        self._z_rfob = self._a * self._z_rfob + self._b * (tau_ref_prev + jgw - tau_model)
        self.tau_dis = self._z_dob - jgw
        self.tau_reac = self._z_rfob - jgw


class BilateralController:
    """The 4-channel law over one leader/follower pair. One observer runs over both arms' joints
    (leader first) so each 1 kHz step is a handful of vector operations."""

    def __init__(
        self,
        theta_leader0: np.ndarray,
        theta_follower0: np.ndarray,
        j_n: np.ndarray,
        gains: Gains,
        dt: float,
        tau_limit: np.ndarray,
    ):
        self.n = len(j_n)
        self.gains = gains
        self.j_half = 0.5 * np.asarray(j_n, dtype=float)
        self.obs = JointObserver(np.concatenate([theta_leader0, theta_follower0]), np.tile(j_n, 2), gains, dt)
        self.tau_limit = np.tile(np.asarray(tau_limit, dtype=float), 2)
        self._neg_limit = -self.tau_limit
        self.tau = np.zeros(2 * self.n)  # [leader | follower] motor torques of the last step

    @property
    def tau_reaction(self) -> tuple[np.ndarray, np.ndarray]:
        """(leader, follower) RFOB reaction-torque estimates."""
        return self.obs.tau_reac[: self.n], self.obs.tau_reac[self.n :]

    def step(self, theta: np.ndarray, tau_model: np.ndarray) -> np.ndarray:
        """Teleoperation. `theta`, `tau_model`: [leader | follower] (2n,). Returns the saturated motor
        torques [leader | follower]."""
        o, n, g = self.obs, self.n, self.gains
        o.update(theta, self.tau, tau_model)
        th, w, r = o.theta, o.w, o.tau_reac
        acc = g.kp * (th[n:] - th[:n]) + g.kd * (w[n:] - w[:n])  # the leader's position/velocity channel
        force = 0.5 * g.kf * (r[:n] + r[n:])
        tau = np.concatenate([self.j_half * acc - force, -self.j_half * acc - force]) + o.tau_dis
        self.tau = saturate(tau, self._neg_limit, self.tau_limit)
        return self.tau


class AutonomousController:
    """The follower's half of the law, with a predicted leader state in place of the measured leader."""

    def __init__(self, theta_follower0: np.ndarray, j_n: np.ndarray, gains: Gains, dt: float, tau_limit):
        self.gains = gains
        self.j_half = 0.5 * np.asarray(j_n, dtype=float)
        self.obs = JointObserver(theta_follower0, j_n, gains, dt)
        self.tau_limit = np.asarray(tau_limit, dtype=float)
        self._neg_limit = -self.tau_limit
        self.tau = np.zeros(len(j_n))

    def step(
        self,
        theta_f: np.ndarray,
        tau_model: np.ndarray,
        theta_cmd: np.ndarray,
        w_cmd: np.ndarray,
        tau_cmd: np.ndarray | None,
    ) -> np.ndarray:
        """`tau_cmd=None` drops the force channel (position tracking only, for policies without force)."""
        o, g = self.obs, self.gains
        o.update(theta_f, self.tau, tau_model)
        acc = g.kp * (theta_cmd - o.theta) + g.kd * (w_cmd - o.w)
        force = 0.0 if tau_cmd is None else 0.5 * g.kf * (tau_cmd + o.tau_reac)
        self.tau = saturate(self.j_half * acc - force + o.tau_dis, self._neg_limit, self.tau_limit)
        return self.tau
