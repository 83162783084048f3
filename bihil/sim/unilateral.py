"""Unilateral (position-only) teleoperation of one pair: the comparison to bilateral control that the paper draws.

The leader is free in the operator's hand: its motors only cancel its own gravity and friction (the identified
model the observers use), so the hand moves it and feels nothing of the follower. The follower tracks the leader's
position and velocity with the follower half of the 4-channel law with its force channel dropped
(`AutonomousController` with `tau_cmd=None`, bihil/sim/controller.py): the DOB makes it a stiff position servo
that pushes through a contact instead of yielding to it. Setting `kf = 0` in the bilateral law is not this: there
the leader's DOB cancels the hand's torque as a disturbance and the hand can barely move the leader.

`UnilateralController` has `BilateralController`'s constructor, `step` and `obs`, so a simulator loop can use
either (bench/pegs.py swaps it in for `--unilateral`).
"""

from __future__ import annotations

import numpy as np

from bihil.sim.controller import AutonomousController, Gains, JointObserver, saturate


class UnilateralController:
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
        self.follower = AutonomousController(theta_follower0, j_n, gains, dt, tau_limit)
        # One observer over both arms, as the bilateral controller's: velocities and reaction torques for the log.
        self.obs = JointObserver(np.concatenate([theta_leader0, theta_follower0]), np.tile(j_n, 2), gains, dt)
        self.tau_limit = np.tile(np.asarray(tau_limit, dtype=float), 2)
        self.tau = np.zeros(2 * self.n)

    def step(self, theta: np.ndarray, tau_model: np.ndarray) -> np.ndarray:
        """`theta`, `tau_model`: [leader | follower] (2n,). Returns the saturated motor torques [leader | follower]."""
        n, o = self.n, self.obs
        o.update(theta, self.tau, tau_model)
        tau_f = self.follower.step(theta[n:], tau_model[n:], o.theta[:n], o.w[:n], None)
        self.tau = saturate(np.concatenate([tau_model[:n], tau_f]), -self.tau_limit, self.tau_limit)
        return self.tau
