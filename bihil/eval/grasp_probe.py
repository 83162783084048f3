"""Where a policy's grasps land against the scripted hand's: the first diagnosis of a low level that picks nothing.

A `GraspProbe` watches one closed-loop trial (`closed_loop.run_rollouts(..., watchers=...)`). At the first check it
plans the trial's task as the scripted operator would, from the trial's own facts (`make_plan` of the task module),
and takes, per subtask and arm pair, the pose of the pair's first `close` waypoint: the grasp. Then, whenever a
follower's gripper starts to close (its opening falls below `close_fraction` of the open width, after being open)
while the subtask the referee is at has a grasp for that pair, it writes down the follower's TCP against that
grasp: the position error in the arm's base frame, for a 6-DOF arm the angle between the finger axes and between
the opening directions (modulo 180 degrees: the two fingers are alike), the closest the TCP had come to the grasp
point since the subtask began, and the opening the gripper settles at (closed on nothing: about 0).

Only the simulator is read, after the referee's check; the policy sees nothing of it."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bihil.sim.alpha import quat_to_mat
from bihil.sim.task import GRIP_CLOSE, angle_between

SETTLE_CHECKS = 50  # checks (at the camera rate) after a close starts at which its final opening is read


@dataclass
class GraspEvent:
    t: float
    subtask: str
    pair: str
    dx_mm: float  # follower TCP minus the grasp, in the arm's base frame
    dy_mm: float
    dz_mm: float
    dist_mm: float
    closest_mm: float  # the closest the TCP came to the grasp point in this subtask before closing
    axis_deg: float | None  # angle between the finger axes (6-DOF arms)
    opening_deg: float | None  # angle between the opening directions, modulo 180 degrees
    grip_open: float  # the arm's open gripper [m] / [rad], what final_opening compares with
    grasp_mm: tuple[float, float, float]  # the scripted grasp's position, the arm's base frame
    final_opening: float | None = None  # the gripper joint SETTLE_CHECKS checks later [m] / [rad]


def pose_error(tcp: np.ndarray, grasp: np.ndarray) -> dict[str, float | None]:
    """Base-frame poses (x, y, z[, pitch | qw, qx, qy, qz]) -> position error [mm] and, for quaternion poses, the
    finger axis (tcp z) and opening direction (tcp y, modulo 180 degrees) angles [deg]."""
    d = (np.asarray(tcp[:3]) - np.asarray(grasp[:3])) * 1000.0
    out: dict[str, float | None] = {
        "dx_mm": float(d[0]), "dy_mm": float(d[1]), "dz_mm": float(d[2]), "dist_mm": float(np.linalg.norm(d)),
        "axis_deg": None, "opening_deg": None,
    }  # fmt: skip
    if len(tcp) == 7 and len(grasp) == 7:
        r_t, r_g = quat_to_mat(tcp[3:]), quat_to_mat(grasp[3:])
        out["axis_deg"] = math.degrees(angle_between(r_t[:, 2], r_g[:, 2]))
        out["opening_deg"] = math.degrees(
            min(angle_between(r_t[:, 1], r_g[:, 1]), angle_between(-r_t[:, 1], r_g[:, 1]))
        )
    return out


def follow_slopes(events: list[dict[str, Any]], min_events: int = 3) -> dict[str, dict[str, float]] | None:
    """Across trials, does a policy close where the object is? Per horizontal base axis of the events' grasps
    (one subtask's, one pair's): the spread (std, mm) of the scripted grasp, of the policy's TCP at the close, and
    the least-squares slope of TCP on grasp: 1 follows the object, 0 goes to one spot wherever it stands. None:
    fewer than `min_events` events or grasps that do not vary."""
    if len(events) < min_events:
        return None
    g = np.array([e["grasp_mm"] for e in events], dtype=float)
    tcp = g + np.array([[e["dx_mm"], e["dy_mm"], e["dz_mm"]] for e in events], dtype=float)
    out = {}
    for i, axis in enumerate("xy"):
        var = float(np.var(g[:, i]))
        if var <= 0.0:
            return None
        cov = float(np.mean((g[:, i] - g[:, i].mean()) * (tcp[:, i] - tcp[:, i].mean())))
        out[axis] = {"grasp_std_mm": float(np.std(g[:, i])), "tcp_std_mm": float(np.std(tcp[:, i])),
                     "slope": cov / var}  # fmt: skip
    return out


class GraspProbe:
    """A `closed_loop.Watcher` for one trial; `events` holds what it saw (`summary()` as plain rows)."""

    def __init__(self, cfg: dict[str, Any], close_fraction: float = 0.7):
        if not 0.0 < close_fraction < 1.0:
            raise ValueError(f"grasp probe: close_fraction={close_fraction} must be in (0, 1)")
        self.cfg, self.close_fraction = cfg, close_fraction
        self.events: list[GraspEvent] = []
        self._grasps: list[dict[str, np.ndarray]] | None = None
        self._open: dict[str, bool] = {}
        self._closest: dict[str, float] = {}
        self._subtask = -1
        self._pending: list[tuple[int, GraspEvent, str]] = []

    def _plan(self, world) -> list[dict[str, np.ndarray]]:
        task, sim = self.cfg["task"], self.cfg["sim"]
        # The waypoint noise of the plan's rng moves a free waypoint by about a millimetre; a grasp has none.
        plan = world.module.make_plan(world.scene, task["subtasks"], sim["operator"], np.random.default_rng(0))
        out = []
        for sub in plan:
            grasps = {}
            for pair, wps in sub.waypoints.items():
                close = next((w for w in wps if w.grip == GRIP_CLOSE), None)
                if close is not None:
                    grasps[pair] = np.asarray(close.pose, dtype=float)
            out.append(grasps)
        return out

    def __call__(self, k: int, world) -> None:
        if self._grasps is None:
            self._grasps = self._plan(world)
        t = k * world.dt
        i = len(world.tracker.completed)
        if i != self._subtask:
            self._subtask, self._closest = i, {}
        grasps = self._grasps[i] if i < len(self._grasps) else {}
        qpos = world.data.qpos
        for name, ps in world.pairs.items():
            q = qpos[ps.follower.qpos]
            arm = ps.pair.arm
            opening = float(q[-1])
            threshold = self.close_fraction * float(arm.grip_open)
            for when, ev, pair in list(self._pending):
                if pair == name and k >= when:
                    ev.final_opening = opening
                    self._pending.remove((when, ev, pair))
            if name not in grasps:
                self._open[name] = opening >= threshold
                continue
            tcp = np.asarray(arm.fk(q[:-1]), dtype=float)
            dist = float(np.linalg.norm(tcp[:3] - grasps[name][:3]) * 1000.0)
            self._closest[name] = min(self._closest.get(name, math.inf), dist)
            was_open = self._open.get(name, True)
            self._open[name] = opening >= threshold
            if was_open and opening < threshold:
                sub = self.cfg["task"]["subtasks"][i]["name"]
                grasp_mm = tuple(float(v) * 1000.0 for v in grasps[name][:3])
                ev = GraspEvent(t=round(t, 3), subtask=sub, pair=name, closest_mm=self._closest[name],
                                grip_open=float(arm.grip_open), grasp_mm=grasp_mm,
                                **pose_error(tcp, grasps[name]))  # fmt: skip
                self.events.append(ev)
                self._pending.append((k + SETTLE_CHECKS * world.camera_every, ev, name))

    def summary(self) -> list[dict[str, Any]]:
        return [asdict(e) for e in self.events]
