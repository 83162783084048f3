"""The scripted human operator: one hand per LEADER, each moving its leader along the plan, on one clock.

A hand is a soft joint-space impedance around a planned trajectory (minimum-jerk along the arm model's
`interpolate` between waypoints, then the arm's IK), plus a squeezing or opening force on the leader's
gripper. It only ever applies torque to its leader: a follower moves because its bilateral controller makes
it. Like a person, a hand moves on once its leader has converged to a waypoint (or a patience timeout
passes), not on a clock. A subtask's plan names the hands that act (`SubtaskPlan.waypoints`); they start
together after a short pause, the subtask ends once every one of them is through its waypoints, and a hand
not named holds where it is. A subtask the checks see missed is tried again (`retries`); one with a fumble plan
may be fumbled on purpose first (`fumble_prob`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bihil.sim.robot import ArmModel
from bihil.sim.task import GRIP_CLOSE, SubtaskPlan, Waypoint

WOBBLE_DRIVEN_FRACTION = 0.6  # of a free move's duration; the rest and the settle let the offset fade
GRIP_STILL = 0.02  # [m/s] a squeezing gripper counts as shut once its finger moves slower than this
GRIP_OPEN_TOL = 0.004  # [m] an opening gripper counts as open this close to its open target
MOVING_TOL = 1e-3  # [rad] a waypoint whose joint path spans less than this is a grip-only step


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


def hand_gains(op_cfg: dict, arm: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    """The hand's (stiffness, damping) for this arm model from `sim.operator.stiffness/damping[arm.name]`."""
    out = []
    for key in ("stiffness", "damping"):
        table = op_cfg[key]
        if arm.name not in table:
            raise ValueError(f"sim.operator.{key} has no entry for arm model {arm.name!r}; it has {sorted(table)}")
        v = np.asarray(table[arm.name], dtype=float)
        if v.shape != (len(arm.joints),):
            raise ValueError(
                f"sim.operator.{key}.{arm.name}: {v.shape[0]} values, the arm has {len(arm.joints)} joints {arm.joints}"
            )
        out.append(v)
    return out[0], out[1]


class Hand:
    """One hand on one leader: runs a list of waypoints, then holds the last target."""

    def __init__(self, arm: ArmModel, op_cfg: dict, rng: np.random.Generator, theta0: np.ndarray, dt: float):
        self.arm = arm
        self.n = len(arm.joints) - 1  # arm joints; the gripper is last
        self.dt = dt
        self.k, self.d = hand_gains(op_cfg, arm)
        self.tol = float(op_cfg["converge_tol"])
        self.patience = float(op_cfg["converge_timeout_s"])
        self.grip_force = float(op_cfg["grip_force"])
        self.rng = rng
        self.grip_open = arm.grip_open
        self.wobble_rad = float(op_cfg.get("wobble_rad", 0.0))
        self.wobble_tau = float(op_cfg.get("wobble_tau_s", 0.3))
        self.wobble_idle_rad = float(op_cfg.get("wobble_idle_rad", 0.0))
        self.wobble_carry_rad = float(op_cfg.get("wobble_carry_rad", 0.0))
        if self.wobble_rad < 0 or self.wobble_tau <= 0 or self.wobble_idle_rad < 0 or self.wobble_carry_rad < 0:
            raise ValueError(
                f"sim.operator: wobble_rad {self.wobble_rad}, wobble_idle_rad {self.wobble_idle_rad} and "
                f"wobble_carry_rad {self.wobble_carry_rad} must be >= 0 and wobble_tau_s {self.wobble_tau} > 0"
            )
        self.wobble = np.zeros(self.n)  # the hand's current offset from the plan [rad]
        # Where the hand "means" to be: the plan's last target, starting from the leader's pose.
        self._pose = arm.fk(theta0[: self.n])
        self._q_path = np.repeat(theta0[None, : self.n], 1, axis=0)
        self._dq_path = np.zeros_like(self._q_path)
        self._waypoints: list[Waypoint] = []
        self._wp = -1
        self._phase = "hold"  # hold (between and outside its subtasks) | move | settle
        self._idle = False  # holding with no part in the coming or current subtask (the idle drift's case)
        self._t_phase = 0.0
        self._phase_end = 0.0
        self._grip = "open"
        self._contact = False
        self._moving = False
        self._steady = False
        self._dwell = 0.0
        self.finished = True
        # At a `look` waypoint: (its index, whether the hand has waited long enough) -> the waypoints from it on,
        # planned from what the hand sees then, or None: wait (what it holds still moves); asked each step.
        self.look: Callable[[int, bool], list[Waypoint] | None] | None = None

    # --- the plan -------------------------------------------------------------------------------------
    def hold(self, t: float, until: float, idle: bool) -> None:
        """Stay at the last target (the pause before a subtask, or a subtask this hand is not in); `idle`: the
        subtask that comes next does not name this hand (it drifts with `wobble_idle_rad`)."""
        self._phase = "hold"
        self._idle = idle
        self._t_phase = t
        self._phase_end = until
        self._q_path = self._q_path[-1:]
        self._dq_path = np.zeros_like(self._q_path)

    def start(self, t: float, waypoints: list[Waypoint]) -> None:
        if not waypoints:
            raise ValueError("a hand named in a subtask's plan needs at least one waypoint")
        self._waypoints = waypoints
        self._wp = 0
        self.finished = False
        self._start_waypoint(t, waypoints[0])

    def _start_waypoint(self, t: float, wp: Waypoint) -> None:
        if len(wp.pose) != self.arm.pose_dim:
            raise ValueError(
                f"waypoint pose {wp.pose} has {len(wp.pose)} entries; arm {self.arm.name!r} takes {self.arm.pose_dim}"
            )
        n = max(2, int(round(wp.duration / self.dt)))
        path = self.arm.interpolate(self._pose, np.asarray(wp.pose, dtype=float), min_jerk(np.linspace(0.0, 1.0, n)))
        self._q_path = self.arm.ik(path, self._q_path[-1])
        self._dq_path = np.gradient(self._q_path, self.dt, axis=0)
        self._pose = np.asarray(wp.pose, dtype=float)
        self._grip = wp.grip
        self._contact = wp.contact
        self._moving = bool(np.max(np.abs(self._q_path[-1] - self._q_path[0])) > MOVING_TOL)
        self._phase = "move"
        self._t_phase = t
        self._phase_end = t + wp.duration
        self._dwell = wp.dwell
        self._steady = wp.steady

    def _next(self, t: float) -> None:
        self._wp += 1
        if self._wp < len(self._waypoints):
            if self._waypoints[self._wp].look and self.look is not None:
                self._phase, self._t_phase = "look", t  # holds the last target meanwhile
                self._try_look(t)
                return
            self._start_waypoint(t, self._waypoints[self._wp])
        else:
            self.finished = True  # holds the last target, phase "settle", until the operator moves on

    def _try_look(self, t: float) -> None:
        rest = self.look(self._wp, t - self._t_phase >= self.patience)
        if rest is not None:
            self._waypoints = self._waypoints[: self._wp] + rest
            self._start_waypoint(t, self._waypoints[self._wp])

    def update(self, t: float, theta: np.ndarray, w: np.ndarray) -> None:
        """Advance through the waypoints: a move ends on the clock, a settle on convergence (or the dwell of a
        contact waypoint, or the patience timeout)."""
        if self.finished:
            return
        if self._phase == "move" and t >= self._phase_end:
            self._phase = "settle"
            self._t_phase = t
        elif self._phase == "look":
            self._try_look(t)
        elif self._phase == "settle":
            waited = t - self._t_phase
            if self._contact:
                if waited >= self._dwell:
                    self._next(t)
            elif self._converged(theta, w) or waited >= self.patience:
                self._next(t)

    def _converged(self, theta: np.ndarray, w: np.ndarray) -> bool:
        arm_ok = np.max(np.abs(self._q_path[-1] - theta[: self.n])) < self.tol
        if self._grip == GRIP_CLOSE:
            grip_ok = abs(w[self.n]) < GRIP_STILL  # squeezed shut on whatever is between the fingers
        else:
            grip_ok = theta[self.n] > self.grip_open - GRIP_OPEN_TOL
        return bool(arm_ok and grip_ok)

    # --- the torque -----------------------------------------------------------------------------------
    def torque(self, t: float, theta: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The torque the hand applies to its leader's joints at time t."""
        n = self.n
        if self._phase == "move":
            i = min(int((t - self._t_phase) / self.dt), len(self._q_path) - 1)
            q_ref, dq_ref = self._q_path[i], self._dq_path[i]
        else:
            q_ref, dq_ref = self._q_path[-1], 0.0
        if self.wobble_rad > 0 or self.wobble_idle_rad > 0 or self.wobble_carry_rad > 0:
            q_ref = q_ref + self._step_wobble(t)
        tau = np.empty(n + 1)
        tau[:n] = self.k[:n] * (q_ref - theta[:n]) + self.d[:n] * (dq_ref - w[:n])
        if self._grip == GRIP_CLOSE:
            tau[n] = -self.grip_force - self.d[n] * w[n]
        else:
            tau[n] = self.k[n] * (self.grip_open - theta[n]) - self.d[n] * w[n]
        return tau

    def _step_wobble(self, t: float) -> np.ndarray:
        """Advance the Ornstein-Uhlenbeck offset by one step: driven during the first part of a free move with
        the gripper open (the hand homes in on the waypoint at the end, as a person does, and carries an object
        steadily), decaying otherwise; with `wobble_idle_rad`, driven at that spread while the hand holds its leader
        still with the gripper open and has no part in the coming subtask (a hand resting on an arm; a hand about
        to move holds still: drifting there too cost the cups oracle a trial, docs/results.md 2026-12-24); with
        `wobble_carry_rad`, driven at that spread during the first part of a free move with the gripper closed (a
        carry), so the demonstrations also show a carried object drifting off its path and brought back."""
        a = self.dt / self.wobble_tau
        self.wobble *= 1.0 - a
        early = t - self._t_phase < WOBBLE_DRIVEN_FRACTION * (self._phase_end - self._t_phase)
        free = self._phase == "move" and self._moving and not self._contact and not self._steady
        if free and early and self._grip != GRIP_CLOSE and self.wobble_rad > 0:
            self.wobble += self.wobble_rad * math.sqrt(2.0 * a) * self.rng.standard_normal(self.n)
        elif free and early and self._grip == GRIP_CLOSE and self.wobble_carry_rad > 0:
            self.wobble += self.wobble_carry_rad * math.sqrt(2.0 * a) * self.rng.standard_normal(self.n)
        elif self._phase == "hold" and self._idle and self._grip != GRIP_CLOSE and self.wobble_idle_rad > 0:
            self.wobble += self.wobble_idle_rad * math.sqrt(2.0 * a) * self.rng.standard_normal(self.n)
        return self.wobble

    def pose_home(self) -> np.ndarray:
        return self._pose.copy()


def _pair(planned: dict[str, list[Waypoint]] | None, pair: str) -> list[Waypoint] | None:
    return None if planned is None else planned[pair]


class ScriptedOperator:
    """The subtask state machine over the hands; call `torque(t, theta, w)` once per control step with each
    pair's leader state (dicts keyed by pair name) and apply what it returns to the leaders."""

    def __init__(
        self,
        plan: list[SubtaskPlan],
        arms: dict[str, ArmModel],
        op_cfg: dict,
        rng: np.random.Generator,
        theta0: dict[str, np.ndarray],
        dt: float,
        missed: Callable[[int], bool] | None = None,
        sees: Any = None,
    ):
        """`arms`/`theta0`: each pair's arm model and the leader's start joints. `missed(k)`: whether subtask k
        is not done although every subtask before it is (what the person sees at the end of its moves); needed
        when `op_cfg["retries"]` > 0. `sees`: the simulator's state (MjData) that a subtask's `refine` plans
        from, as it starts and at each `look` waypoint (None: every subtask runs the plan made at the start)."""
        for sub in plan:
            unknown = sorted(set(sub.waypoints) - set(arms))
            if unknown or not sub.waypoints:
                raise ValueError(
                    f"subtask {sub.name!r}: its plan names hands {sorted(sub.waypoints)}; the world's pairs are "
                    f"{sorted(arms)}"
                )
        self.plan = plan
        self.pairs = list(arms)
        self.hands = {p: Hand(arms[p], op_cfg, rng, theta0[p], dt) for p in self.pairs}
        self._hands = list(self.hands.items())
        self.pause_range = tuple(op_cfg["pause_s"])
        self.rng = rng
        self.retries = int(op_cfg.get("retries", 0))
        if self.retries < 0:
            raise ValueError(f"sim.operator.retries={self.retries}: must be >= 0")
        self.fumble_prob = float(op_cfg.get("fumble_prob", 0.0))
        if not 0.0 <= self.fumble_prob <= 1.0:
            raise ValueError(f"sim.operator.fumble_prob={self.fumble_prob}: a probability, in [0, 1]")
        if self.fumble_prob > 0 and self.retries < 1:
            raise ValueError(
                f"sim.operator.fumble_prob={self.fumble_prob} needs sim.operator.retries >= 1 (a fumbled subtask is "
                f"tried again); it is {self.retries}"
            )
        if self.retries and missed is None:
            raise ValueError("sim.operator.retries > 0 needs the subtask checks (missed=...)")
        self.missed = missed
        self.sees = sees
        self._retries_left = self.retries
        self.retried: list[tuple[str, float]] = []  # (subtask, time the retry began)
        self.fumbled: list[tuple[str, float]] = []  # (subtask, time the fumbled first try began)
        # (start, end) of each fumbled try: the moves a low level must not learn (`excluded_spans`).
        self._fumble_spans: list[tuple[float, float]] = []
        self._fumble_start: float | None = None  # the fumbled try under way
        self._sub = 0
        self._pausing = True
        self._pause_end = 0.0
        self._active: list[tuple[str, Hand]] = []  # the hands the current subtask names, in pair order
        self.spans: list[SubtaskSpan] = []
        self._span_start = 0.0
        self.done = False
        self._start_pause(0.0)

    @property
    def subtask_index(self) -> int:
        return min(self._sub, len(self.plan) - 1)

    def _start_pause(self, t: float) -> None:
        self._pausing = True
        self._pause_end = t + float(self.rng.uniform(*self.pause_range))
        coming = self.plan[self._sub].waypoints
        for p, h in self.hands.items():
            h.hold(t, self._pause_end, idle=p not in coming)

    def _start_subtask(self, t: float, retry: bool = False) -> None:
        self._pausing = False
        sub = self.plan[self._sub]
        waypoints = sub.waypoints
        refine, sees = sub.refine, self.sees
        # The coin is drawn only where a fumble can happen, so fumble_prob 0 leaves every recording as it was.
        if not retry and sub.fumble is not None and self.fumble_prob > 0 and self.rng.uniform() < self.fumble_prob:
            waypoints, refine = sub.fumble, None
            self.fumbled.append((sub.name, t))
            self._fumble_start = t
        elif refine is not None and sees is not None:
            waypoints = refine(sees, 0, True)
        self._active = [(p, h) for p, h in self._hands if p in waypoints]
        for p, h in self._active:
            h.look = None if refine is None or sees is None else (lambda k, now, p=p: _pair(refine(sees, k, now), p))
            h.start(t, waypoints[p])

    def _end_of_subtask(self, t: float) -> None:
        """Every named hand is through: try again, or the next subtask (after a pause), or done."""
        sub = self.plan[self._sub]
        if self._fumble_start is not None:
            self._fumble_spans.append((self._fumble_start, t))
            self._fumble_start = None
        if self._retries_left > 0 and self.missed(self._sub):  # retries > 0 needs `missed` (__init__)
            self._retries_left -= 1
            self.retried.append((sub.name, t))
            self._start_subtask(t, retry=True)
            return
        self._retries_left = self.retries
        self.spans.append(SubtaskSpan(sub.name, sub.instruction, self._span_start, t))
        self._span_start = t
        self._sub += 1
        if self._sub >= len(self.plan):
            self.done = True
            for h in self.hands.values():
                h.hold(t, t, idle=True)
            return
        self._start_pause(t)

    def excluded_spans(self, t_end: float) -> list[tuple[float, float]]:
        """(start_s, end_s) of every fumbled try, the one under way at `t_end` closed there: the recording's
        `excluded_s` (its moves are kept out of the low level's targets; the high level sees them)."""
        open_ = [] if self._fumble_start is None or t_end <= self._fumble_start else [(self._fumble_start, t_end)]
        return [*self._fumble_spans, *open_]

    def step(self, t: float, theta: dict[str, np.ndarray], w: dict[str, np.ndarray]) -> None:
        """Advance the plan to time t."""
        if self.done:
            return
        if self._pausing:
            if t >= self._pause_end:
                self._start_subtask(t)
            return
        busy = False
        for p, h in self._active:
            if not h.finished:
                h.update(t, theta[p], w[p])
                busy = busy or not h.finished
        if not busy:
            self._end_of_subtask(t)

    def torque(self, t: float, theta: dict[str, np.ndarray], w: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Each hand's torque on its leader at time t (advancing the plan first)."""
        self.step(t, theta, w)
        return {p: h.torque(t, theta[p], w[p]) for p, h in self._hands}
