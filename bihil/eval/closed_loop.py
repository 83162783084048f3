"""Closed-loop rollouts: a policy drives the followers (every arm pair's) in the simulator the demos were recorded in.

    trial_plan(cfg, variant) -> [TrialSpec]      which configurations and seeds (never a training seed)
    run_rollout(cfg, policy, trial) -> Rollout   one trial, policy in the loop

Per control step (1 kHz, `sim.timestep`), as `run_episode` records: at a camera step the task's subtask
checks and the failure check run on the state the cameras see; at a high-level tick (`eval.high_rate_hz`)
the high level updates its command / SPR / keyframe memory; at a low-level tick (`eval.low_rate_hz`) the
low level gives the next leader state; every step the follower's half of the 4-channel law
(`AutonomousController`) tracks the command (`CommandInterpolator`), by position only when the policy
has no force channel. A trial ends on success (every subtask done), on a failure, or at the time limit."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bihil.eval.policies import EvalPolicy, LiveFrames, PrivilegedObservation, RobotObservation, TrialSetup
from bihil.eval.schedule import CommandInterpolator, HierarchySchedule
from bihil.seeds import aggregate_seeds, check_unused, eval_seed, training_seeds

END_SUCCESS, END_FAILURE, END_TIME_LIMIT = "success", "failure", "time_limit"


@dataclass(frozen=True)
class TrialSpec:
    variant: str
    configuration: str
    trial: int  # index within the configuration
    seed: int
    film: bool = False  # record a video and the high-level trace plot of this trial


@dataclass
class Rollout:
    variant: str
    configuration: str
    trial: int
    seed: int
    n_subtasks: int
    completed: list[str]
    completed_at: list[float]
    end: str  # success | failure | time_limit
    failure: str | None
    sim_s: float  # simulated seconds
    wall_s: float
    policy_s: float  # inside the policy's ticks, rendering excluded
    render_s: float  # rendering + JPEG for the policy
    reset_s: float = 0.0  # the policy's reset (the oracle records its demonstration here)
    n_high_ticks: int = 0
    n_low_ticks: int = 0
    trace: list[dict[str, Any]] = field(default_factory=list)  # per high tick: t, subtask, spr, memory...
    n_video_frames: int = 0  # frames handed to `on_frame` (filmed trials)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.end == END_SUCCESS

    @property
    def n_completed(self) -> int:
        return len(self.completed)

    def summary(self) -> dict[str, Any]:
        """One flat row (no trace / video): what the report and the CSV take."""
        return {
            "variant": self.variant,
            "configuration": self.configuration,
            "trial": self.trial,
            "seed": self.seed,
            "n_subtasks": self.n_subtasks,
            "n_completed": self.n_completed,
            "success": self.success,
            "end": self.end,
            "failure": self.failure or "",
            "sim_s": round(self.sim_s, 3),
            "wall_s": round(self.wall_s, 3),
            "policy_s": round(self.policy_s, 3),
            "render_s": round(self.render_s, 3),
            "reset_s": round(self.reset_s, 3),
            "completed_at": ";".join(f"{t:.2f}" for t in self.completed_at),
            **{k: v for k, v in self.extra.items() if isinstance(v, int | float | str | bool)},
        }


def trial_plan(cfg: Mapping[str, Any], variant: str) -> list[TrialSpec]:
    """`eval.trials_per_configuration` trials of every configuration (`eval.configurations`, default the
    task's), on seeds of the eval stream. A seed that a recorded demo or an aggregation rollout used is
    refused: the trials are states no model was trained on."""
    ev, task = cfg["eval"], cfg["task"]
    confs = list(ev["configurations"] or task["configurations"])
    unknown = [c for c in confs if c not in task["configurations"]]
    if unknown:
        raise ValueError(f"eval.configurations: {unknown} not in task {task['name']}'s {task['configurations']}")
    n = int(ev["trials_per_configuration"])
    if n < 1:
        raise ValueError(f"eval.trials_per_configuration={n}: must be >= 1")
    film = int(ev["video"]["trial"]) if ev["video"]["enabled"] else -1
    taken = [(training_seeds(cfg), "a recording"), (aggregate_seeds(cfg), "an aggregation rollout")]
    plan = []
    for conf in confs:
        ci = list(task["configurations"]).index(conf)
        for k in range(n):
            seed = eval_seed(cfg, ci, k)
            check_unused(seed, f"eval: trial {conf}/{k}", taken, "eval.seed_stream")
            plan.append(TrialSpec(variant, conf, k, seed, film=k == film))
    return plan


# --- one rollout ---


def run_rollout(
    cfg: Mapping[str, Any],
    policy: EvalPolicy,
    trial: TrialSpec,
    on_frame: Callable[[np.ndarray], None] | None = None,
) -> Rollout:
    """Run one trial with `policy` in the loop. `cfg` is the full plain config. A filmed trial hands every
    camera view (all cameras side by side, RGB) at `eval.video.fps` to `on_frame` (e.g. a video writer)."""
    from bihil.sim.controller import AutonomousController
    from bihil.sim.episode import SimWorld

    wall0 = time.perf_counter()
    ev, task = cfg["eval"], cfg["task"]
    film = trial.film and on_frame is not None
    render = bool(policy.needs_images or film)
    world = SimWorld(dict(cfg), trial.configuration, trial.seed, render=render)  # picks the GL backend first
    import mujoco

    try:
        sched = HierarchySchedule.from_config(cfg)
        if sched.dt != world.dt:
            raise ValueError(f"eval: schedule period {sched.dt} s differs from the world's {world.dt} s")
        pairs = list(world.pairs.values())  # the recording's order: the low level's state / action layout
        model, data = world.model, world.data
        followers = [p.follower for p in pairs]
        # Each follower runs its own half of the 4-channel law on its slice of the command, which lays out
        # quantity by quantity the joints of every pair in order (bihil/train/low_level_dataset.py).
        ctrls = [AutonomousController(p.q_home, p.j_n, world.gains, world.dt, p.tau_limit) for p in pairs]
        model_torques = [p.follower_model_torque for p in pairs]  # the recording's identified model
        sizes = [len(f.dof) for f in followers]
        n_j = sum(sizes)
        cuts = np.cumsum([0, *sizes])
        slices = [slice(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        q_home = np.concatenate([p.q_home for p in pairs])
        interp = CommandInterpolator(ev["interpolation"], sched.low_every, np.concatenate([q_home, np.zeros(2 * n_j)]))
        frames = LiveFrames(world, list(task["cameras"]))
        tracker, failed = world.tracker, world.failed
        n_max = int(round(float(ev["time_limit_s"]) / world.dt))
        stall_s = float(ev["stall_s"])
        video_every = max(1, int(round(1.0 / (float(ev["video"]["fps"]) * world.dt)))) if film else 0
        n_video = 0
        r0 = time.perf_counter()
        # Only an oracle learns which trial this is; a trained system is reset blind, as on a real robot.
        policy.reset(TrialSetup(trial.configuration, trial.seed) if policy.privileged else None)
        reset_s = time.perf_counter() - r0
        qpos, qfrc_bias, ctrl_arr = data.qpos, data.qfrc_bias, data.ctrl
        f_qpos = np.concatenate([f.qpos for f in followers])
        leader_act = np.concatenate([p.leader.act for p in pairs])
        leader_dof = np.concatenate([p.leader.dof for p in pairs])
        end, failure, wrong = END_TIME_LIMIT, None, None
        policy_s, n_high, n_low = 0.0, 0, 0
        trace: list[dict[str, Any]] = []
        force = bool(policy.force)
        k = 0
        for k in range(n_max):  # noqa: B007 (k is the trial's length afterwards)
            if sched.is_camera(k):
                t = k * world.dt
                tracker.update(t, data)
                failure = failed(data)
                if failure:
                    end = END_FAILURE
                    break
                # Success is the state now (every ball in place, every drawer shut ...), not the latched checks.
                wrong = world.final_state(data) if tracker.all_done else None
                if tracker.all_done and wrong is None:
                    end = END_SUCCESS
                    break
                since = t - (tracker.completed_at[-1] if tracker.completed_at else 0.0)
                if stall_s > 0 and since > stall_s:
                    why = f"final state: {wrong}" if wrong else f"no subtask completed in {stall_s:g} s"
                    end, failure = END_FAILURE, f"stalled: {why}"
                    break
                if film and k % video_every == 0:
                    on_frame(world.cameras.render(data))
                    n_video += 1
            if sched.is_low(k):
                t = k * world.dt
                # The follower as the recording logged it: the observer's state after the last update
                # (velocity and RFOB torque lag the encoder by one 1 ms step, as they do in a real loop).
                robot = RobotObservation(
                    t, k, sched.low_tick_index(k), sched.frame_index(k),
                    {
                        "position": qpos[f_qpos],
                        "velocity": np.concatenate([c.obs.w for c in ctrls]),
                        "effort": np.concatenate([c.obs.tau_reac for c in ctrls]),
                    },
                    frames.at(k),
                )  # fmt: skip
                o = PrivilegedObservation(robot, len(tracker.completed)) if policy.privileged else robot
                r0 = frames.render_s
                p0 = time.perf_counter()
                if sched.is_high(k):
                    hs = policy.high_tick(o)
                    n_high += 1
                    if hs is not None:
                        trace.append(
                            {
                                "t": t,
                                "frame_index": robot.frame_index,
                                "subtask_index": hs.subtask_index,
                                "spr": hs.spr,
                                "keyframe_probs": hs.keyframe_probs,
                                "window_frames": hs.window_frames,
                                "memory": hs.memory,
                                "n_completed": len(tracker.completed),
                            }
                        )
                cmd = policy.low_tick(o)
                n_low += 1
                effort = cmd.effort if (force and cmd.effort is not None) else np.zeros(n_j)
                interp.set(np.concatenate([cmd.position, cmd.velocity, effort]))
                policy_s += time.perf_counter() - p0 - (frames.render_s - r0)
            c = interp.value()
            pos, vel, eff = c[:n_j], c[n_j : 2 * n_j], c[2 * n_j :]
            for fi, ctrl, mt, sl in zip(followers, ctrls, model_torques, slices, strict=True):
                tau_model = mt(qfrc_bias, ctrl.obs.w)
                ctrl_arr[fi.act] = ctrl.step(qpos[fi.qpos], tau_model, pos[sl], vel[sl], eff[sl] if force else None)
            # The leader arms are in the model (hidden, no contacts) but unused: hold them against gravity.
            ctrl_arr[leader_act] = qfrc_bias[leader_dof]
            mujoco.mj_step(model, data)
        if end == END_TIME_LIMIT and wrong:
            failure = f"final state: {wrong}"
        extra: dict[str, Any] = {"renders": frames.renders}
        demo = getattr(policy, "demo", None)
        if demo is not None:  # the oracle: did the demonstration it replays succeed?
            extra["demo_success"] = bool(demo.success)
            extra["demo_n_completed"] = len(demo.completed)
        return Rollout(
            variant=trial.variant,
            configuration=trial.configuration,
            trial=trial.trial,
            seed=trial.seed,
            n_subtasks=len(tracker.names),
            completed=list(tracker.completed),
            completed_at=list(tracker.completed_at),
            end=end,
            failure=failure,
            sim_s=(k + 1 if end == END_TIME_LIMIT else k) * world.dt,  # a check stops before step k runs
            wall_s=time.perf_counter() - wall0,
            policy_s=policy_s,
            render_s=frames.render_s,
            reset_s=reset_s,
            n_high_ticks=n_high,
            n_low_ticks=n_low,
            trace=trace,
            n_video_frames=n_video,
            extra=extra,
        )
    finally:
        world.close()
