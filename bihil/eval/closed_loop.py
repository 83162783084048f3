"""Closed-loop rollouts: a policy drives the followers (every arm pair's) in the simulator the demos were recorded in.

    trial_plan(cfg, variant) -> [TrialSpec]                which configurations and seeds (never a training seed)
    run_rollout(cfg, policy, trial) -> Rollout             one trial, policy in the loop
    run_rollouts(cfg, policies, trials) -> [Rollout]       several trials in lockstep (bihil/eval/lockstep.py)

Per control step (1 kHz, `sim.timestep`), as `run_episode` records: at a camera step the task's subtask
checks and the failure check run on the state the cameras see; at a high-level tick (`eval.high_rate_hz`)
the high level updates its command / SPR / keyframe memory; at a low-level tick (`eval.low_rate_hz`) the
low level gives the next leader state; every step the follower's half of the 4-channel law
(`AutonomousController`) tracks the command (`CommandInterpolator`), by position only when the policy
has no force channel. A trial ends on success (every subtask done), on a failure, or at the time limit.

Several trials can run in lockstep in one process: each has its own world (`TrialLoop`), and at every step
all live trials do the same thing, so the policies' ticks are asked of all of them at once (one batched
model forward: `EvalPolicy.high_ticks` / `low_ticks`). A trial that ends leaves the batch; the others go on.
Each trial's world, seed and order of operations are those it has alone (one trial is a batch of one)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bihil.eval.policies import (
    EvalPolicy,
    HighState,
    LeaderCommand,
    LiveFrames,
    PrivilegedObservation,
    RobotObservation,
    TrialSetup,
)
from bihil.eval.schedule import CommandInterpolator, HierarchySchedule
from bihil.seeds import aggregate_seeds, check_unused, eval_seed, select_seeds, training_seeds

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
    task's), on seeds of the eval stream. A seed that a recorded demo, an aggregation rollout or a select_low
    trial used is refused: the trials are states no model was trained on or chosen by."""
    ev, task = cfg["eval"], cfg["task"]
    confs = list(ev["configurations"] or task["configurations"])
    unknown = [c for c in confs if c not in task["configurations"]]
    if unknown:
        raise ValueError(f"eval.configurations: {unknown} not in task {task['name']}'s {task['configurations']}")
    n = int(ev["trials_per_configuration"])
    if n < 1:
        raise ValueError(f"eval.trials_per_configuration={n}: must be >= 1")
    film = int(ev["video"]["trial"]) if ev["video"]["enabled"] else -1
    taken = [
        (training_seeds(cfg), "a recording"), (aggregate_seeds(cfg), "an aggregation rollout"),
        (select_seeds(cfg), "a select_low trial (choosing among low-level training runs)"),
    ]  # fmt: skip
    plan = []
    for conf in confs:
        ci = list(task["configurations"]).index(conf)
        for k in range(n):
            seed = eval_seed(cfg, ci, k)
            check_unused(seed, f"eval: trial {conf}/{k}", taken, "eval.seed_stream")
            plan.append(TrialSpec(variant, conf, k, seed, film=k == film))
    return plan


def trial_range(cfg: dict[str, Any], variant: str, spec: str) -> list[TrialSpec]:
    """The trials `spec` names of the trial plan: "N" the first N, "A:B" trials A .. B-1 (e.g. ones a table does
    not use), in the plan's order. `eval.trials_per_configuration` in `cfg` grows to the least that holds them."""
    try:
        first, stop = (int(v) for v in spec.split(":")) if ":" in spec else (0, int(spec))
    except ValueError:
        raise ValueError(f"trials {spec!r}: expected N (the first N) or A:B (trials A .. B-1)") from None
    if not 0 <= first < stop:
        raise ValueError(f"trials {spec!r}: expected 0 <= A < B")
    per_conf = -(-stop // len(cfg["eval"]["configurations"] or cfg["task"]["configurations"]))
    cfg["eval"]["trials_per_configuration"] = max(int(cfg["eval"]["trials_per_configuration"]), per_conf)
    return trial_plan(cfg, variant)[first:stop]


# --- rollouts ---

FrameSink = Callable[[np.ndarray], None]
# Called at every referee check with (the control step, the trial's world) after the tracker has updated: a
# diagnosis reads the simulator beside the trial (bench/grasp_miss.py) without touching what the policy sees.
Watcher = Callable[[int, Any], None]


class TrialLoop:
    """One trial's world and the state of its loop, advanced step by step by `run_rollouts`: at a camera step
    `check` (the referee), at a low-level tick `observation` -> the policy -> (`record_high`) `command`, then
    `physics` every step. `policy` is this trial's own (a fork when trials run in lockstep)."""

    def __init__(
        self,
        cfg: Mapping[str, Any],
        sched: HierarchySchedule,
        policy: EvalPolicy,
        trial: TrialSpec,
        on_frame: FrameSink | None = None,
        watch: Watcher | None = None,
    ):
        from bihil.sim.episode import SimWorld

        wall0 = time.perf_counter()
        self.trial, self.policy, self.sched, self.watch = trial, policy, sched, watch
        self.film = trial.film and on_frame is not None
        self.on_frame = on_frame
        render = bool(policy.needs_images or self.film)
        self.world = SimWorld(dict(cfg), trial.configuration, trial.seed, render=render)  # GL backend first
        try:
            self._setup(cfg, sched, policy, wall0)
        except BaseException:
            self.close()
            raise

    def _setup(self, cfg: Mapping[str, Any], sched: HierarchySchedule, policy: EvalPolicy, wall0: float) -> None:
        from bihil.sim.controller import AutonomousController

        ev, task, world, trial = cfg["eval"], cfg["task"], self.world, self.trial
        if sched.dt != world.dt:
            raise ValueError(f"eval: schedule period {sched.dt} s differs from the world's {world.dt} s")
        pairs = list(world.pairs.values())  # the recording's order: the low level's state / action layout
        self.followers = [p.follower for p in pairs]
        # Each follower runs its own half of the 4-channel law on its slice of the command, which lays out
        # quantity by quantity the joints of every pair in order (bihil/train/low_level_dataset.py).
        self.ctrls = [AutonomousController(p.q_home, p.j_n, world.gains, world.dt, p.tau_limit) for p in pairs]
        self.model_torques = [p.follower_model_torque for p in pairs]  # the recording's identified model
        sizes = [len(f.dof) for f in self.followers]
        self.n_j = n_j = sum(sizes)
        cuts = np.cumsum([0, *sizes])
        self.slices = [slice(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        q_home = np.concatenate([p.q_home for p in pairs])
        self.interp = CommandInterpolator(
            ev["interpolation"], sched.low_every, np.concatenate([q_home, np.zeros(2 * n_j)])
        )
        self.frames = LiveFrames(world, list(task["cameras"]))
        self.n_max = int(round(float(ev["time_limit_s"]) / world.dt))
        self.stall_s = float(ev["stall_s"])
        self.video_every = max(1, int(round(1.0 / (float(ev["video"]["fps"]) * world.dt)))) if self.film else 0
        self.n_video = 0
        self.f_qpos = np.concatenate([f.qpos for f in self.followers])
        # Hoisted out of the 1 kHz step: MjData hands out a new view at every attribute read (~1 us each).
        import mujoco

        data = world.data
        self._mj_step, self._model, self._data = mujoco.mj_step, world.model, data
        self._qpos, self._qfrc_bias, self._ctrl = data.qpos, data.qfrc_bias, data.ctrl
        self._arms = [
            (f.act, f.qpos, c, mt, sl)
            for f, c, mt, sl in zip(self.followers, self.ctrls, self.model_torques, self.slices, strict=True)
        ]
        self.leader_act = np.concatenate([p.leader.act for p in pairs])
        self.leader_dof = np.concatenate([p.leader.dof for p in pairs])
        self.end, self.failure, self.wrong = END_TIME_LIMIT, None, None
        self.k_end = self.n_max  # the trial's length in steps (a check stops before its step runs)
        self.policy_s, self.n_high, self.n_low = 0.0, 0, 0
        self.trace: list[dict[str, Any]] = []
        self.force = bool(policy.force)
        self.wall_s = time.perf_counter() - wall0
        r0 = time.perf_counter()
        # Only an oracle learns which trial this is; a trained system is reset blind, as on a real robot.
        policy.reset(TrialSetup(trial.configuration, trial.seed) if policy.privileged else None)
        self.reset_s = time.perf_counter() - r0
        self.wall_s += self.reset_s

    def check(self, k: int) -> bool:
        """The referee at camera step k, on the state the cameras see; True when the trial ends here."""
        world, data, tracker = self.world, self.world.data, self.world.tracker
        t = k * world.dt
        tracker.update(t, data)
        if self.watch is not None:
            self.watch(k, world)
        failure = world.failed(data)
        if failure:
            return self._stop(k, END_FAILURE, failure)
        # Success is the state now (every ball in place, every drawer shut ...), not the latched checks.
        self.wrong = world.final_state(data) if tracker.all_done else None
        if tracker.all_done and self.wrong is None:
            return self._stop(k, END_SUCCESS, None)
        since = t - (tracker.completed_at[-1] if tracker.completed_at else 0.0)
        if self.stall_s > 0 and since > self.stall_s:
            why = f"final state: {self.wrong}" if self.wrong else f"no subtask completed in {self.stall_s:g} s"
            return self._stop(k, END_FAILURE, f"stalled: {why}")
        if self.film and k % self.video_every == 0:
            self.on_frame(world.cameras.render(data))
            self.n_video += 1
        return False

    def _stop(self, k: int, end: str, failure: str | None) -> bool:
        self.end, self.failure, self.k_end = end, failure, k
        return True

    def observation(self, k: int) -> RobotObservation | PrivilegedObservation:
        """What the policy is handed at low-level tick k: the robot's view, or (oracles) the simulator's."""
        sched = self.sched
        # The follower as the recording logged it: the observer's state after the last update
        # (velocity and RFOB torque lag the encoder by one 1 ms step, as they do in a real loop).
        robot = RobotObservation(
            k * self.world.dt, k, sched.low_tick_index(k), sched.frame_index(k),
            {
                "position": self._qpos[self.f_qpos],
                "velocity": np.concatenate([c.obs.w for c in self.ctrls]),
                "effort": np.concatenate([c.obs.tau_reac for c in self.ctrls]),
            },
            self.frames.at(k),
        )  # fmt: skip
        return PrivilegedObservation(robot, len(self.world.tracker.completed)) if self.policy.privileged else robot

    def record_high(self, obs: RobotObservation | PrivilegedObservation, hs: HighState | None) -> None:
        self.n_high += 1
        if hs is None:
            return
        robot = obs.robot if isinstance(obs, PrivilegedObservation) else obs
        self.trace.append(
            {
                "t": robot.t,
                "frame_index": robot.frame_index,
                "subtask_index": hs.subtask_index,
                "spr": hs.spr,
                "keyframe_probs": hs.keyframe_probs,
                "window_frames": hs.window_frames,
                "memory": hs.memory,
                "n_completed": len(self.world.tracker.completed),
            }
        )

    def command(self, cmd: LeaderCommand) -> None:
        self.n_low += 1
        effort = cmd.effort if (self.force and cmd.effort is not None) else np.zeros(self.n_j)
        self.interp.set(np.concatenate([cmd.position, cmd.velocity, effort]))

    def physics(self) -> None:
        """One control step: every follower tracks the interpolated command, then the world steps."""
        n_j, force = self.n_j, self.force
        qpos, qfrc_bias, ctrl_arr = self._qpos, self._qfrc_bias, self._ctrl
        c = self.interp.value()
        pos, vel, eff = c[:n_j], c[n_j : 2 * n_j], c[2 * n_j :]
        for act, q_idx, ctrl, mt, sl in self._arms:
            tau_model = mt(qfrc_bias, ctrl.obs.w)
            ctrl_arr[act] = ctrl.step(qpos[q_idx], tau_model, pos[sl], vel[sl], eff[sl] if force else None)
        # The leader arms are in the model (hidden, no contacts) but unused: hold them against gravity.
        ctrl_arr[self.leader_act] = qfrc_bias[self.leader_dof]
        self._mj_step(self._model, self._data)

    def rollout(self, lockstep: int) -> Rollout:
        """The trial's outcome; `lockstep`: how many trials it started beside (its wall and policy times are
        its share of the steps they ran together)."""
        if self.end == END_TIME_LIMIT and self.wrong:
            self.failure = f"final state: {self.wrong}"
        tracker = self.world.tracker
        extra: dict[str, Any] = {"renders": self.frames.renders, "lockstep": lockstep}
        demo = getattr(self.policy, "demo", None)
        if demo is not None:  # the oracle: did the demonstration it replays succeed?
            extra["demo_success"] = bool(demo.success)
            extra["demo_n_completed"] = len(demo.completed)
        trial = self.trial
        return Rollout(
            variant=trial.variant,
            configuration=trial.configuration,
            trial=trial.trial,
            seed=trial.seed,
            n_subtasks=len(tracker.names),
            completed=list(tracker.completed),
            completed_at=list(tracker.completed_at),
            end=self.end,
            failure=self.failure,
            sim_s=self.k_end * self.world.dt,
            wall_s=self.wall_s,
            policy_s=self.policy_s,
            render_s=self.frames.render_s,
            reset_s=self.reset_s,
            n_high_ticks=self.n_high,
            n_low_ticks=self.n_low,
            trace=self.trace,
            n_video_frames=self.n_video,
            extra=extra,
        )

    def close(self) -> None:
        self.world.close()


def run_rollout(
    cfg: Mapping[str, Any],
    policy: EvalPolicy,
    trial: TrialSpec,
    on_frame: FrameSink | None = None,
) -> Rollout:
    """Run one trial with `policy` in the loop. `cfg` is the full plain config. A filmed trial hands every
    camera view (all cameras side by side, RGB) at `eval.video.fps` to `on_frame` (e.g. a video writer)."""
    return run_rollouts(cfg, [policy], [trial], [on_frame])[0]


def run_rollouts(
    cfg: Mapping[str, Any],
    policies: Sequence[EvalPolicy],
    trials: Sequence[TrialSpec],
    on_frames: Sequence[FrameSink | None] | None = None,
    watchers: Sequence[Watcher | None] | None = None,
) -> list[Rollout]:
    """Trials in lockstep, `policies[i]` (forks of one policy: `EvalPolicy.fork`) driving `trials[i]`. At a
    tick the policies of every live trial are asked together (`high_ticks`, `low_ticks` of their class), so a
    policy with models runs one batched forward; a trial that ends leaves the batch. Outcomes in `trials`'
    order. A trial's wall and policy times are its share of what the trials did together (they sum to the
    batch's), so rollouts per wall second read the same as for trials run one at a time."""
    n = len(trials)
    if n == 0 or len(policies) != n:
        raise ValueError(f"eval: {len(policies)} policies for {n} trials in lockstep (one each, at least one)")
    kind = type(policies[0])
    if any(type(p) is not kind for p in policies) or len({id(p) for p in policies}) != n:
        raise ValueError("eval: trials in lockstep need their own policy each, forks of one (EvalPolicy.fork)")
    sinks = list(on_frames) if on_frames is not None else [None] * n
    watches = list(watchers) if watchers is not None else [None] * n
    if len(sinks) != n or len(watches) != n:
        raise ValueError(f"eval: {len(sinks)} frame sinks and {len(watches)} watchers for {n} trials (one each)")
    sched = HierarchySchedule.from_config(cfg)
    loops: list[TrialLoop] = []
    out: dict[int, Rollout] = {}
    try:
        for p, t, sink, watch in zip(policies, trials, sinks, watches, strict=True):
            loops.append(TrialLoop(cfg, sched, p, t, sink, watch))
        live = list(range(n))
        for k in range(max(loop.n_max for loop in loops)):
            t0 = time.perf_counter()
            if sched.is_camera(k):
                ended = [i for i in live if loops[i].check(k)]
                for i in ended:
                    out[i] = loops[i].rollout(n)
                live = [i for i in live if i not in ended]
                if not live:
                    break
            if sched.is_low(k):
                _policy_ticks(sched, k, [loops[i] for i in live], kind)
            for i in live:
                loops[i].physics()
            share = (time.perf_counter() - t0) / len(live)
            for i in live:
                loops[i].wall_s += share
        for i in live:
            out[i] = loops[i].rollout(n)
        return [out[i] for i in range(n)]
    finally:
        for loop in loops:
            loop.close()


def _policy_ticks(sched: HierarchySchedule, k: int, loops: Sequence[TrialLoop], kind: type[EvalPolicy]) -> None:
    """The high level (at its ticks) and the low level of every live trial, asked once for all of them."""
    obs = [loop.observation(k) for loop in loops]
    policies = [loop.policy for loop in loops]
    r0 = sum(loop.frames.render_s for loop in loops)
    p0 = time.perf_counter()
    if sched.is_high(k):
        for loop, o, hs in zip(loops, obs, kind.high_ticks(policies, obs), strict=True):
            loop.record_high(o, hs)
    for loop, cmd in zip(loops, kind.low_ticks(policies, obs), strict=True):
        loop.command(cmd)
    spent = time.perf_counter() - p0 - (sum(loop.frames.render_s for loop in loops) - r0)
    for loop in loops:
        loop.policy_s += spent / len(loops)
