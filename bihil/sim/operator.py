"""The scripted human operator: a hand that holds the LEADER and moves it along a plan.

The hand is a soft joint-space impedance around a planned trajectory (minimum-jerk in the arm's
cylindrical coordinates between waypoints, then closed-form IK), plus a squeezing or opening force on
the leader's gripper. It only ever applies torque to the leader: the follower moves because the
bilateral controller makes it. Like a person, it moves on once the leader has converged to a waypoint
(or a patience timeout passes), not on a clock, and pauses a little between subtasks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bihil.sim.arm import ArmSpec
from bihil.sim.kinematics import forward_kinematics, inverse_kinematics
from bihil.sim.task import GRIP_CLOSE, SubtaskPlan, Waypoint

WOBBLE_DRIVEN_FRACTION = 0.6  # of a free move's duration; the rest and the settle let the offset fade


def _to_cyl(pose: np.ndarray) -> np.ndarray:
    x, y, z, p = pose
    return np.array([math.atan2(y, x), math.hypot(x, y), z, p])


def _from_cyl(c: np.ndarray) -> np.ndarray:
    yaw, r, z, p = np.moveaxis(c, -1, 0)
    return np.stack([r * np.cos(yaw), r * np.sin(yaw), z, p], axis=-1)


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling on [0, 1]."""
    return s**3 * (10 - 15 * s + 6 * s**2)


@dataclass
class SubtaskSpan:
    """When the operator worked on a subtask (what a person would annotate from the video)."""

    name: str
    instruction: str
    start_s: float
    end_s: float


class ScriptedOperator:
    """State machine over the plan; call `torque(t, theta_leader, w_leader)` once per control step."""

    def __init__(
        self,
        plan: list[SubtaskPlan],
        arm: ArmSpec,
        op_cfg: dict,
        rng: np.random.Generator,
        theta0: np.ndarray,
        dt: float,
        missed: Callable[[int], bool] | None = None,
    ):
        """`missed(k)`: whether subtask k is not done although every subtask before it is (what the person
        sees at the end of its moves); needed when `op_cfg["retries"]` > 0."""
        self.plan = plan
        self.arm = arm
        self.dt = dt
        self.k = np.asarray(op_cfg["stiffness"], dtype=float)
        self.d = np.asarray(op_cfg["damping"], dtype=float)
        self.tol = float(op_cfg["converge_tol"])
        self.patience = float(op_cfg["converge_timeout_s"])
        self.grip_force = float(op_cfg["grip_force"])
        self.pause_range = tuple(op_cfg["pause_s"])
        self.rng = rng
        self.grip_open = arm.ranges[4][1] * 0.85
        self.wobble_rad = float(op_cfg.get("wobble_rad", 0.0))
        self.wobble_tau = float(op_cfg.get("wobble_tau_s", 0.3))
        if self.wobble_rad < 0 or self.wobble_tau <= 0:
            raise ValueError(f"sim.operator: wobble_rad {self.wobble_rad} must be >= 0 and wobble_tau_s > 0")
        self.wobble = np.zeros(4)  # the hand's current offset from the plan [rad]
        self.retries = int(op_cfg.get("retries", 0))
        if self.retries < 0:
            raise ValueError(f"sim.operator.retries={self.retries}: must be >= 0")
        if self.retries and missed is None:
            raise ValueError("sim.operator.retries > 0 needs the subtask checks (missed=...)")
        self.missed = missed
        self._retries_left = self.retries
        self.retried: list[tuple[str, float]] = []  # (subtask, time the retry began)
        # Where the hand "means" to be: the plan's last target, starting from the leader's pose.
        self._pose = forward_kinematics(arm, theta0[:4])
        self._sub = 0
        self._wp = -1
        self._phase = "pause"
        self._phase_end = 0.0
        self._t_phase = 0.0
        self._q_path = np.repeat(theta0[None, :4], 1, axis=0)
        self._dq_path = np.zeros_like(self._q_path)
        self._grip = "open"
        self._contact = False
        self._moving = False
        self.spans: list[SubtaskSpan] = []
        self._span_start = 0.0
        self.done = False
        self._start_pause(0.0)

    # --- plan bookkeeping -------------------------------------------------------------------------
    @property
    def subtask_index(self) -> int:
        return min(self._sub, len(self.plan) - 1)

    def _start_pause(self, t: float) -> None:
        self._phase = "pause"
        self._t_phase = t
        self._phase_end = t + float(self.rng.uniform(*self.pause_range))
        self._q_path = self._q_path[-1:]
        self._dq_path = np.zeros_like(self._q_path)

    def _start_waypoint(self, t: float, wp: Waypoint) -> None:
        start, goal = _to_cyl(self._pose), _to_cyl(np.asarray(wp.pose))
        goal[0] = start[0] + (goal[0] - start[0] + math.pi) % (2 * math.pi) - math.pi  # shortest yaw
        n = max(2, int(round(wp.duration / self.dt)))
        s = min_jerk(np.linspace(0.0, 1.0, n))[:, None]
        path = _from_cyl(start + s * (goal - start))
        self._q_path = inverse_kinematics(self.arm, path)
        self._dq_path = np.gradient(self._q_path, self.dt, axis=0)
        self._pose = np.asarray(wp.pose, dtype=float)
        self._grip = wp.grip
        self._contact = wp.contact
        self._moving = bool(np.max(np.abs(self._q_path[-1] - self._q_path[0])) > 1e-3)  # not a grip-only step
        self._phase = "move"
        self._t_phase = t
        self._phase_end = t + wp.duration
        self._dwell = wp.dwell

    def _advance(self, t: float) -> None:
        """The current phase is over: start the next waypoint, pause or finish."""
        sub = self.plan[self._sub]
        if self._phase == "pause":
            self._wp = 0
            self._start_waypoint(t, sub.waypoints[0])
            return
        self._wp += 1
        if self._wp < len(sub.waypoints):
            self._start_waypoint(t, sub.waypoints[self._wp])
            return
        if self._retries_left > 0 and self.missed(self._sub):  # retries > 0 needs `missed` (__init__)
            self._retries_left -= 1
            self.retried.append((sub.name, t))
            self._wp = 0
            self._start_waypoint(t, sub.waypoints[0])
            return
        self._retries_left = self.retries
        self.spans.append(SubtaskSpan(sub.name, sub.instruction, self._span_start, t))
        self._span_start = t
        self._sub += 1
        if self._sub >= len(self.plan):
            self.done = True
            self._phase = "hold"
            return
        self._start_pause(t)

    # --- the hand ---------------------------------------------------------------------------------
    def _converged(self, theta: np.ndarray, w: np.ndarray) -> bool:
        arm_ok = np.max(np.abs(self._q_path[-1] - theta[:4])) < self.tol
        if self._grip == GRIP_CLOSE:
            grip_ok = abs(w[4]) < 0.02  # squeezed shut on whatever is between the fingers
        else:
            grip_ok = theta[4] > self.grip_open - 0.004
        return bool(arm_ok and grip_ok)

    def torque(self, t: float, theta: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The torque the hand applies to the leader's joints at time t."""
        if not self.done:
            if self._phase == "pause" and t >= self._phase_end:
                self._advance(t)
            elif self._phase == "move" and t >= self._phase_end:
                self._phase = "settle"
                self._t_phase = t
            elif self._phase == "settle":
                waited = t - self._t_phase
                if self._contact:
                    if waited >= self._dwell:
                        self._advance(t)
                elif self._converged(theta, w) or waited >= self.patience:
                    self._advance(t)
        if self._phase == "move":
            i = min(int((t - self._t_phase) / self.dt), len(self._q_path) - 1)
            q_ref, dq_ref = self._q_path[i], self._dq_path[i]
        else:
            q_ref, dq_ref = self._q_path[-1], 0.0
        if self.wobble_rad > 0:
            q_ref = q_ref + self._step_wobble(t)
        tau = np.empty(5)
        tau[:4] = self.k[:4] * (q_ref - theta[:4]) + self.d[:4] * (dq_ref - w[:4])
        if self._grip == GRIP_CLOSE:
            tau[4] = -self.grip_force - self.d[4] * w[4]
        else:
            tau[4] = self.k[4] * (self.grip_open - theta[4]) - self.d[4] * w[4]
        return tau

    def _step_wobble(self, t: float) -> np.ndarray:
        """Advance the Ornstein-Uhlenbeck offset by one step: driven during the first part of a free move with
        the gripper open (the hand homes in on the waypoint at the end, as a person does, and carries a ball
        steadily), decaying otherwise."""
        a = self.dt / self.wobble_tau
        self.wobble *= 1.0 - a
        early = t - self._t_phase < WOBBLE_DRIVEN_FRACTION * (self._phase_end - self._t_phase)
        free = self._phase == "move" and self._moving and not self._contact and self._grip != GRIP_CLOSE
        if free and early:
            self.wobble += self.wobble_rad * math.sqrt(2.0 * a) * self.rng.standard_normal(4)
        return self.wobble

    def pose_home(self) -> np.ndarray:
        return self._pose.copy()
