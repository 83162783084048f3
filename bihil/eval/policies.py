"""What the closed-loop evaluator drives the follower with: one interface, one adapter per kind of policy.

    EvalPolicy.reset(setup)                   a new trial (setup: the trial's TrialSetup, privileged policies only)
    EvalPolicy.high_tick(obs) -> HighState    at the high-level rate (None: no high level)
    EvalPolicy.low_tick(obs) -> LeaderCommand at the low-level rate: the predicted leader state

What a policy sees is one of two types, and the evaluator picks by `EvalPolicy.privileged`:
- `RobotObservation`: what a real robot has (the clock, the follower's angle / velocity / RFOB torque, the
  camera frames). A trained system gets only this, and `reset(None)`: no seed, no configuration.
- `PrivilegedObservation`: that, plus what only the simulator knows (the subtask checks passed so far), with
  the `TrialSetup` (configuration, seed) at reset. Oracles only (the scripted operator, the oracle high level).
Trained components refuse the privileged type (`robot_only`), so it cannot reach them by accident.

Kinds (`VARIANTS`):
- `trained`: the paper's models as training left them: the high level from its run directory's checkpoint
  (`HighLevelStepper`, with its keyframe memory), the low level from `policy.pt` (`LowLevelRunner`, with
  action chunking / temporal ensembling), live frames embedded by the same frozen encoder as the cache.
- `oracle`: the scripted operator's demonstration for the trial's seed (recorded by `run_episode` in the
  same world), its leader angle / velocity / RFOB torque replayed at the low-level rate through the
  autonomous path. It proves the evaluation sound: what a perfect low-level policy would score.
- `hold`: the start pose, forever (a known outcome: nothing completes)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bihil.data.layout import follower_leader_arms
from bihil.paths import resolve
from bihil.runs_layout import HIGH, LOW, RunsLayout
from bihil.variants import ORACLE_HIGH, SYSTEMS, System, get_system

QUANTITIES = ("position", "velocity", "effort")


# The systems are the registry's (bihil/variants.py): each pairs a high level with a low level, or is an oracle.
VariantSpec = System
VARIANTS = SYSTEMS
get_variant = get_system


@dataclass
class LeaderCommand:
    """The leader state the follower's controller tracks; `effort` None = position only (no force)."""

    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray | None = None


@dataclass
class HighState:
    """What the high level decided at a tick (for the low level, and for the plot)."""

    subtask_index: int
    spr: float | None = None
    keyframe_probs: list[float] | None = None
    window_frames: list[int] = field(default_factory=list)
    memory: list[int] = field(default_factory=list)  # keyframes after this tick's update (frame indices)


class LiveFrames:
    """The current camera frames, rendered only when someone asks (most low-level ticks reuse a chunk and
    need no image). Frames go through JPEG like the recorded ones, so the policies see what they were
    trained on (same encoder, same quality). It keeps the world's cameras behind a closure, not the world:
    a policy holding the frames has no attribute that leads to the simulator's state."""

    def __init__(self, world, cameras: list[str]):
        cams, data = world.cameras, world.data
        self._capture = None if cams is None else (lambda: cams.capture(data))
        self.cameras = list(cameras)
        self._k = -1
        self._jpegs: list[bytes] | None = None
        self._rgb: dict[str, np.ndarray] = {}
        self.render_s = 0.0
        self.renders = 0

    def at(self, step: int) -> LiveFrames:
        if step != self._k:
            self._k, self._jpegs, self._rgb = step, None, {}
        return self

    def jpegs(self) -> list[bytes]:
        """JPEG bytes per camera, in `cameras` order."""
        if self._jpegs is None:
            import time

            if self._capture is None:
                raise RuntimeError("eval: the policy needs camera frames but the world renders none")
            t0 = time.perf_counter()
            self._jpegs = self._capture()
            self.render_s += time.perf_counter() - t0
            self.renders += 1
        return self._jpegs

    def rgb(self, camera: str) -> np.ndarray:
        if camera not in self._rgb:
            from bihil.data.images import decode_jpeg

            i = self.cameras.index(camera)
            img, why = decode_jpeg(self.jpegs()[i])
            if img is None:
                raise RuntimeError(f"eval: live frame of camera {camera} did not decode ({why})")
            self._rgb[camera] = img
        return self._rgb[camera]

    # A Mapping-like view (camera -> RGB) for `LowLevelRunner.step`, which indexes it only when querying.
    def __getitem__(self, camera: str) -> np.ndarray:
        return self.rgb(camera)

    def keys(self):
        return list(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)


Mapping.register(LiveFrames)


@dataclass(frozen=True)
class RobotObservation:
    """What a real robot has at a tick, and all a trained system is handed."""

    t: float  # seconds since the start of the trial
    step: int  # control step
    low_tick: int  # low-level tick index
    frame_index: int  # camera frame index (camera-rate timeline, as in the recordings)
    follower: dict[str, np.ndarray]  # position / velocity / effort (RFOB), as recorded
    frames: LiveFrames | None


@dataclass(frozen=True)
class TrialSetup:
    """Privileged: which trial this is (an oracle re-runs the scripted demonstration of this seed)."""

    configuration: str
    seed: int


@dataclass(frozen=True)
class PrivilegedObservation:
    """The simulator's view, for oracles only: the robot's observation and the subtask checks passed so far."""

    robot: RobotObservation
    n_completed: int


def robot_only(obs: Any, who: str) -> RobotObservation:
    """`obs` if it is a `RobotObservation`; a trained system handed anything else (privileged state) is a bug."""
    if not isinstance(obs, RobotObservation):
        raise TypeError(f"{who}: a trained system is handed a {type(obs).__name__}; it may see a RobotObservation only")
    return obs


def privileged_only(obs: Any, who: str) -> PrivilegedObservation:
    if not isinstance(obs, PrivilegedObservation):
        raise TypeError(f"{who}: an oracle needs a PrivilegedObservation, got a {type(obs).__name__}")
    return obs


def no_setup(setup: TrialSetup | None, who: str) -> None:
    """A trained system is reset without the trial's seed and configuration."""
    if setup is not None:
        raise TypeError(f"{who}: a trained system is handed the trial's setup {setup}; it may see none")


def the_setup(setup: TrialSetup | None, who: str) -> TrialSetup:
    if not isinstance(setup, TrialSetup):
        raise TypeError(f"{who}: an oracle needs the trial's TrialSetup at reset, got {setup!r}")
    return setup


class EvalPolicy:
    """Base: subclasses fill in the ticks. `force`: the effort channel is commanded; `needs_images`: the
    world must render (the evaluator renders anyway for a filmed trial); `privileged`: the evaluator hands
    it `PrivilegedObservation`s and the `TrialSetup` (oracles), otherwise `RobotObservation`s and None."""

    name = "policy"
    force = True
    needs_images = False
    privileged = False

    def reset(self, setup: TrialSetup | None) -> None:
        no_setup(setup, self.name)

    def high_tick(self, obs: RobotObservation | PrivilegedObservation) -> HighState | None:
        if not self.privileged:
            robot_only(obs, self.name)
        return None

    def low_tick(self, obs: RobotObservation | PrivilegedObservation) -> LeaderCommand:
        raise NotImplementedError

    def close(self) -> None:  # noqa: B027 (optional hook)
        pass

    # --- several trials in lockstep (bihil/eval/lockstep.py) ---

    def fork(self) -> EvalPolicy:
        """A policy for another trial run alongside this one, in the same state as a fresh one. The default
        is a deep copy (a policy without models); a policy with models shares them (`HierarchicalPolicy`)."""
        import copy

        return copy.deepcopy(self)

    @classmethod
    def high_ticks(
        cls, policies: Sequence[EvalPolicy], obs: Sequence[RobotObservation | PrivilegedObservation]
    ) -> list[HighState | None]:
        """`high_tick` of several trials' policies (forks of one) at once; a policy with models batches them."""
        return [p.high_tick(o) for p, o in zip(policies, obs, strict=True)]

    @classmethod
    def low_ticks(
        cls, policies: Sequence[EvalPolicy], obs: Sequence[RobotObservation | PrivilegedObservation]
    ) -> list[LeaderCommand]:
        """`low_tick` of several trials' policies (forks of one) at once; a policy with models batches them."""
        return [p.low_tick(o) for p, o in zip(policies, obs, strict=True)]


class HoldPolicy(EvalPolicy):
    """Commands the follower's pose at the trial's first tick, at rest: it stays home; nothing completes."""

    name = "hold"

    def reset(self, setup: TrialSetup | None) -> None:
        no_setup(setup, self.name)
        self.q: np.ndarray | None = None

    def low_tick(self, obs: RobotObservation) -> LeaderCommand:
        if self.q is None:
            self.q = np.array(robot_only(obs, self.name).follower["position"], dtype=np.float64)
        z = np.zeros_like(self.q)
        return LeaderCommand(self.q, z, z)


def unfumbled(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The config the evaluation's scripted operator runs: the recording's, but it never fumbles on purpose
    (`sim.operator.fumble_prob` makes recovery demonstrations; an oracle is the operator at its best)."""
    out = dict(cfg)
    out["sim"] = dict(cfg["sim"], operator=dict(cfg["sim"]["operator"], fumble_prob=0.0))
    return out


class OraclePolicy(EvalPolicy):
    """The scripted operator's demonstration in the trial's world, replayed at the low-level rate (every
    pair's leader: both hands of a bimanual task).

    `reset` records the teleoperated demo for (configuration, seed) without cameras; low tick i returns the
    recorded leader at tick i + `offset` (clamped to the last sample: the leader rests at the end)."""

    name = "oracle"
    privileged = True

    def __init__(self, cfg: Mapping[str, Any], low_every: int, offset: int):
        self.cfg, self.low_every, self.offset = cfg, int(low_every), int(offset)
        self.demo = None
        self._traj: dict[str, np.ndarray] = {}

    def fork(self) -> OraclePolicy:
        return OraclePolicy(self.cfg, self.low_every, self.offset)

    def reset(self, setup: TrialSetup | None) -> None:
        from bihil.sim.episode import run_episode

        conf, seed = the_setup(setup, self.name).configuration, setup.seed
        self.demo = run_episode(unfumbled(self.cfg), f"oracle_{conf}_{seed}", conf, seed, render=False)
        # Every pair's leader, in the recording's order: the layout the closed loop splits over the followers.
        _, leaders = follower_leader_arms(list(self.demo.joints), f"oracle demo {self.demo.episode_id}")
        self._traj = {
            q: np.concatenate([np.asarray(self.demo.joints[a][q]) for a in leaders], axis=1)[:: self.low_every]
            for q in QUANTITIES
        }
        names = [s["name"] for s in self.cfg["task"]["subtasks"]]
        self._span_start = np.array([s.start_s for s in self.demo.spans])
        self._span_end = np.array([s.end_s for s in self.demo.spans])
        self._span_index = np.array([names.index(s.name) for s in self.demo.spans])

    @property
    def n_joints(self) -> int:
        """Joints of every pair's leader together (the width of one quantity of a command)."""
        return int(self._traj["position"].shape[1])

    @property
    def demo_success(self) -> bool:
        return bool(self.demo is not None and self.demo.success)

    def high_tick(self, obs: PrivilegedObservation) -> HighState | None:
        """The demonstration's own subtask and SPR at this time (ground truth, for the plot)."""
        if not len(self._span_start):
            return None
        t = privileged_only(obs, self.name).robot.t
        i = int(np.clip(np.searchsorted(self._span_start, t, side="right") - 1, 0, len(self._span_start) - 1))
        length = max(self._span_end[i] - self._span_start[i], 1e-9)
        spr = float(np.clip((t - self._span_start[i]) / length, 0.0, 1.0))
        return HighState(int(self._span_index[i]), spr)

    def low_tick(self, obs: PrivilegedObservation) -> LeaderCommand:
        if self.demo is None:
            raise RuntimeError("oracle: low_tick before reset()")
        n = len(self._traj["position"])
        i = min(privileged_only(obs, self.name).robot.low_tick + self.offset, n - 1)
        return LeaderCommand(*(self._traj[q][i] for q in QUANTITIES))


# --- the trained models ---


def _runs_at(cfg: Mapping[str, Any], runs_dir: str) -> RunsLayout:
    """The task's layout under `runs_dir` (a config path), or under `paths.runs_dir` when it is empty."""
    return RunsLayout(resolve(runs_dir), str(cfg["task"]["name"])) if runs_dir else RunsLayout.from_config(cfg)


def low_candidate(cfg: Mapping[str, Any], runs: RunsLayout, variant: str) -> int:
    """Which training run of a low-level variant the evaluation loads from `runs`: `eval.low_candidate` when set;
    with `low.select.candidates` > 1 the one the select_low stage chose (its selection.json); else 0."""
    chosen = cfg["eval"].get("low_candidate")
    if chosen is not None:
        return int(chosen)
    if int(cfg["low"]["select"]["candidates"]) <= 1:
        return 0
    path = runs.selection_path(variant)
    try:
        doc = json.loads(path.read_text())
        return int(doc["chosen"])
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path}: no choice among the {cfg['low']['select']['candidates']} training runs of low level {variant!r} "
            "(low.select.candidates); run the select_low stage (the pipeline, or flows/select_low.py), or name one "
            "with eval.low_candidate=K"
        ) from None
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a select_low result ({err}); run the select_low stage again") from None


def _low_policy_file(cfg: Mapping[str, Any], runs: RunsLayout, variant: str) -> Path:
    from bihil.policy.checkpoints import POLICY_FILE

    return runs.low_candidate_dir(variant, low_candidate(cfg, runs, variant)) / POLICY_FILE


def models_layout(cfg: Mapping[str, Any], level: str) -> RunsLayout:
    """The runs directory the evaluation reads one level's models from: `eval.<level>_runs_dir`, else
    `paths.runs_dir`."""
    return _runs_at(cfg, str(cfg["eval"].get(f"{level}_runs_dir") or ""))


def high_run_dir(cfg: Mapping[str, Any], variant: str) -> Path:
    """The high level the evaluation loads: `train_high`'s run dir, or with `aggregate.rounds` = R > 0 the
    aggregate stage's round R (a rollout of round r loads round r - 1 through a config with rounds = r - 1)."""
    runs = models_layout(cfg, HIGH)
    rounds = int(cfg["aggregate"]["rounds"])
    return runs.round_high_dir(variant, rounds) if rounds > 0 else runs.train_dir(HIGH, variant)


def low_policy_path(cfg: Mapping[str, Any], variant: str) -> Path:
    return _low_policy_file(cfg, models_layout(cfg, LOW), variant)


def low_ensemble_paths(cfg: Mapping[str, Any], variant: str) -> list[Path]:
    """The policy files of `eval.low_ensemble_runs_dirs` for a low-level variant (the run-time ensemble's other
    members; [] without one)."""
    dirs = cfg["eval"].get("low_ensemble_runs_dirs") or []
    return [_low_policy_file(cfg, _runs_at(cfg, str(d)), variant) for d in dirs]


def load_high_level(cfg: Mapping[str, Any], variant: str):
    """(model, high config section) of a trained high-level variant, from its run directory."""
    from bihil.policy.checkpoints import LAST, checkpoint_dir, load_checkpoint
    from bihil.policy.high_level import HighLevelPolicy
    from bihil.variants import HIGH_VARIANTS

    if variant not in HIGH_VARIANTS:
        raise ValueError(f"eval: unknown high-level variant {variant!r}; expected one of {sorted(HIGH_VARIANTS)}")
    high = dict(cfg["high"])
    high.update(HIGH_VARIANTS[variant])
    ckpts = checkpoint_dir(high_run_dir(cfg, variant))
    path = ckpts / cfg["eval"]["high_checkpoint"]
    if not path.exists():
        path = ckpts / LAST
    if not path.exists():
        raise FileNotFoundError(
            f"{ckpts}: no high-level checkpoint ({cfg['eval']['high_checkpoint']} or {LAST}) for variant "
            f"{variant}; train it first (bihil.train.high_level)"
        )
    state = load_checkpoint(path)
    sd = state["model"]
    try:
        emb_dim, n_cameras = int(sd["in_norm.weight"].shape[0]), int(sd["cam_emb"].shape[0])
        n_subtasks = int(sd["cmd_head.weight"].shape[0])
    except KeyError as err:
        raise RuntimeError(f"{path}: not a high-level policy checkpoint (no {err} in its weights)") from err
    task = cfg["task"]
    names = [s["name"] for s in task["subtasks"]]
    saved = state.get("extra", {}).get("subtask_names")
    if n_subtasks != len(names) or (saved is not None and list(saved) != names):
        raise ValueError(f"{path}: trained on subtasks {saved or n_subtasks}, the task has {names}")
    if n_cameras != len(task["cameras"]):
        raise ValueError(f"{path}: trained on {n_cameras} cameras, the task has {list(task['cameras'])}")
    state_dim = int(sd["state_proj.weight"].shape[1]) if "state_proj.weight" in sd else 0
    trained = state.get("extra", {}).get("high", {})
    spec = (list(high.get("state_quantities") or []), high.get("state_joints"))
    was = (list(trained.get("state_quantities") or []), trained.get("state_joints"))
    if bool(state_dim) != bool(spec[0]) or (trained and was != spec):
        raise ValueError(
            f"{path}: trained with high.state_quantities={was[0]} high.state_joints={was[1]}, the config has "
            f"{spec[0]} / {spec[1]}; evaluate with the training's settings"
        )
    model = HighLevelPolicy.from_config(
        high, emb_dim=emb_dim, n_cameras=n_cameras, n_subtasks=n_subtasks, state_dim=state_dim
    )
    try:
        model.load_state_dict(sd)
    except RuntimeError as err:
        raise RuntimeError(f"{path}: weights do not fit the `high` config's sizes ({err})") from err
    return model.eval(), high


class OracleHighLevel:
    """A high level that reads the simulator: the command is the subtask after the completed ones, the SPR
    the time spent in it over the demonstration's duration of it.

    The annotated segments do not end where the subtask checks pass (the operator lets go and backs off
    first), so the command moves on `lag_k` after check k passed, lag_k = the scripted demonstration's own
    segment end minus its check time, both from the trial's seed (`reset` runs that demo without cameras).
    A low level that fails under it fails by itself."""

    def __init__(self, cfg: Mapping[str, Any]):
        self.cfg = cfg
        self.names = [s["name"] for s in cfg["task"]["subtasks"]]
        self.lag = np.zeros(len(self.names))
        self.duration = np.ones(len(self.names))
        self._done = 0  # completions seen
        self._start = 0.0  # when the current command began
        self._switch_at: float | None = None  # when the command moves on (a check passed)
        self.use_spr = True

    def fork(self) -> OracleHighLevel:
        return OracleHighLevel(self.cfg)

    def reset(self, setup: TrialSetup | None) -> None:
        from bihil.sim.episode import run_episode

        conf, seed = the_setup(setup, "oracle high level").configuration, setup.seed
        demo = run_episode(unfumbled(self.cfg), f"oracle_high_{conf}_{seed}", conf, seed, render=False)
        self.set_timing(demo.spans, dict(zip(demo.completed, demo.completed_at, strict=True)))
        self._done, self._start, self._switch_at = 0, 0.0, None

    def set_timing(self, spans, done_at: Mapping[str, float]) -> None:
        """Lags and durations from a demonstration's segments and check times. A subtask the demonstration
        did not reach (a cut-off demo) gets no lag and the median duration of the others."""
        spans = {s.name: s for s in spans}
        known = [max(s.end_s - s.start_s, 1e-3) for s in spans.values()]
        fallback = float(np.median(known)) if known else 1.0
        for k, n in enumerate(self.names):
            s = spans.get(n)
            self.duration[k] = max(s.end_s - s.start_s, 1e-3) if s is not None else fallback
            self.lag[k] = max(s.end_s - done_at[n], 0.0) if s is not None and n in done_at else 0.0

    def tick(self, obs: PrivilegedObservation) -> HighState:
        t, n_completed = privileged_only(obs, "oracle high level").robot.t, obs.n_completed
        k = min(self._done, len(self.names) - 1)
        if n_completed > self._done and self._done < len(self.names):
            if self._switch_at is None:  # check k just passed: move on after the demo's lag
                self._switch_at = t + self.lag[k]
            if t >= self._switch_at:
                self._done, self._start, self._switch_at = self._done + 1, t, None
                k = min(self._done, len(self.names) - 1)
        spr = float(np.clip((t - self._start) / self.duration[k], 0.0, 1.0))
        return HighState(k, spr)


class TrainedHighLevel:
    """A trained high level at evaluation: embed the current frame of every camera, step the
    `HighLevelStepper` (keyframe memory inside). Same interface as `OracleHighLevel`."""

    def __init__(self, stepper, image_encoder):
        self.stepper, self.encoder = stepper, image_encoder
        self.use_spr = bool(stepper.model.use_spr)

    def reset(self) -> None:
        self.stepper.reset()

    def tick(self, obs: RobotObservation) -> HighState:
        obs = robot_only(obs, "trained high level")
        emb = self.encoder.embed_jpegs(obs.frames.jpegs())  # (cameras, D), cameras in task order
        return self._state(self.stepper.step(obs.frame_index, emb, self.stepper.state_of(obs.follower)))

    @staticmethod
    def _state(out) -> HighState:
        return HighState(out.subtask_index, out.spr, out.keyframe_probs, list(out.window_frames), list(out.memory_out))

    def fork(self) -> TrainedHighLevel:
        return TrainedHighLevel(self.stepper.fork(), self.encoder)

    @staticmethod
    def ticks(highs: Sequence[TrainedHighLevel], obs: Sequence[RobotObservation]) -> list[HighState]:
        """One tick of several trials' high levels (forks of one): every trial's frames embedded in one
        encoder call, the steppers in one forward pass."""
        from bihil.policy.high_level import HighLevelStepper

        obs = [robot_only(o, "trained high level") for o in obs]
        emb = embed_frames(highs[0].encoder, [o.frames for o in obs])
        steppers = [h.stepper for h in highs]
        states = [s.state_of(o.follower) for s, o in zip(steppers, obs, strict=True)]
        outs = HighLevelStepper.step_batch(
            steppers, [o.frame_index for o in obs], emb, None if states[0] is None else states
        )
        return [TrainedHighLevel._state(out) for out in outs]


def embed_frames(encoder, frames: Sequence[LiveFrames]) -> list[np.ndarray]:
    """Several trials' current frames through the image encoder at once: (cameras, D) per trial."""
    jpegs = [f.jpegs() for f in frames]
    flat = encoder.embed_jpegs([j for js in jpegs for j in js])
    cuts = np.cumsum([0, *(len(js) for js in jpegs)])
    return [flat[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)]


class HierarchicalPolicy(EvalPolicy):
    """A high level (trained, the oracle, or none for Bi-ACT) over a trained low level.

    High tick: the high level's command (as the instruction's embedding) and SPR, kept until the next tick.
    Low tick: the `LowLevelRunner` (chunking) on the live images, the follower state and the held command /
    SPR. `stepper`: a `HighLevelStepper` (embedded with `image_encoder`) or an `OracleHighLevel`; with the
    oracle the system is privileged, but its low level is still handed the robot's observation only."""

    needs_images = True

    def __init__(
        self,
        name: str,
        low_runner,
        stepper=None,
        image_encoder=None,
        instructions: list[str] | None = None,
        instruction_embeddings: Mapping[str, np.ndarray] | None = None,
        cameras: list[str] | None = None,
    ):
        self.name = name
        self.low, self.stepper = low_runner, stepper
        self.high = None
        if stepper is not None:
            self.high = stepper if isinstance(stepper, OracleHighLevel) else TrainedHighLevel(stepper, image_encoder)
        self.privileged = isinstance(self.high, OracleHighLevel)
        v = low_runner.policy.variant
        self.force = bool(v.force)
        self.cameras = list(cameras or low_runner.spec.cameras)
        if (v.instruction or v.spr) and self.high is None:
            raise ValueError(f"eval {name}: the low level needs a command / SPR but there is no high level")
        if v.spr and not self.high.use_spr:
            raise ValueError(f"eval {name}: the low level needs the SPR, the high level predicts none")
        self._instr: list[np.ndarray] = []
        if v.instruction:
            missing = [s for s in instructions or [] if s not in (instruction_embeddings or {})]
            if not instructions or missing:
                raise ValueError(f"eval {name}: no instruction embeddings for {missing or 'the task'}")
            self._instr = [np.asarray(instruction_embeddings[s], np.float32) for s in instructions]
        self._state: HighState | None = None
        self._args = (name, stepper, image_encoder, instructions, instruction_embeddings, cameras)

    def fork(self) -> HierarchicalPolicy:
        """The same models (one low-level network, one high level, one encoder) with the per-trial state of
        a fresh policy: the action chunks, the high level's window and keyframe memory, the held command."""
        name, stepper, encoder, instructions, embeddings, cameras = self._args
        if stepper is not None:
            stepper = stepper.fork()
        return HierarchicalPolicy(name, self.low.fork(), stepper, encoder, instructions, embeddings, cameras)

    def reset(self, setup: TrialSetup | None) -> None:
        self.low.reset()
        if self.privileged:
            self.high.reset(setup)
        else:
            no_setup(setup, self.name)
            if self.high is not None:
                self.high.reset()
        self._state = None

    def high_tick(self, obs: RobotObservation | PrivilegedObservation) -> HighState | None:
        robot = self._robot(obs)
        if self.high is None:
            return None
        self._state = self.high.tick(obs if self.privileged else robot)
        return self._state

    def _robot(self, obs: RobotObservation | PrivilegedObservation) -> RobotObservation:
        """What the trained parts see: the robot's observation (unwrapped from the oracle high level's view)."""
        return privileged_only(obs, self.name).robot if self.privileged else robot_only(obs, self.name)

    def low_tick(self, obs: RobotObservation | PrivilegedObservation) -> LeaderCommand:
        return self._command(self.low.step(*self._low_request(obs)))

    def _low_request(self, obs: RobotObservation | PrivilegedObservation) -> tuple:
        """What the low level is given: (the robot's frames, its follower state, the held command, SPR)."""
        robot = self._robot(obs)
        v = self.low.policy.variant
        instr = spr = None
        if self.high is not None:
            if self._state is None:
                raise RuntimeError(f"eval {self.name}: low tick before the first high tick")
            instr = self._instr[self._state.subtask_index] if v.instruction else None
            spr = self._state.spr if v.spr else None
        return robot.frames, robot.follower, instr, spr

    def _command(self, act: Mapping[str, np.ndarray]) -> LeaderCommand:
        return LeaderCommand(act["position"], act["velocity"], act.get("effort") if self.force else None)

    # Several trials (forks of one policy) in lockstep: one encoder call, one high-level forward and one
    # low-level forward for all of them. One trial alone takes the single-trial path.

    @classmethod
    def high_ticks(cls, policies, obs) -> list[HighState | None]:
        first = policies[0]
        if len(policies) == 1 or first.high is None or first.privileged:
            return super().high_ticks(policies, obs)
        states = TrainedHighLevel.ticks(
            [p.high for p in policies], [p._robot(o) for p, o in zip(policies, obs, strict=True)]
        )
        for p, st in zip(policies, states, strict=True):
            p._state = st
        return states

    @classmethod
    def low_ticks(cls, policies, obs) -> list[LeaderCommand]:
        from bihil.policy.low_level import LowLevelRunner

        if len(policies) == 1:
            return super().low_ticks(policies, obs)
        requests = [p._low_request(o) for p, o in zip(policies, obs, strict=True)]
        acts = LowLevelRunner.step_batch([p.low for p in policies], requests)
        return [p._command(a) for p, a in zip(policies, acts, strict=True)]


def load_trained(cfg: Mapping[str, Any], variant: str) -> HierarchicalPolicy:
    spec = get_variant(variant)
    if spec.kind != "trained":
        raise ValueError(f"eval: variant {variant} is not a trained policy")
    import torch

    from bihil.data.layout import DatasetLayout
    from bihil.policy.high_level import HighLevelStepper
    from bihil.policy.low_level import LowLevelRunner, load_policy

    ev = cfg["eval"]
    torch.set_num_threads(int(ev["torch_threads"]))
    task = cfg["task"]
    low = load_policy(low_policy_path(cfg, spec.low), map_location=ev["device"])
    if low.cfg.variant != spec.low:
        raise ValueError(f"{low_policy_path(cfg, spec.low)}: holds variant {low.cfg.variant}, expected {spec.low}")
    if list(low.spec.cameras) != list(task["cameras"]):
        raise ValueError(
            f"{low_policy_path(cfg, spec.low)}: trained on cameras {low.spec.cameras}, task has {task['cameras']}"
        )
    members = [load_policy(path, map_location=ev["device"]) for path in low_ensemble_paths(cfg, spec.low)]
    runner = LowLevelRunner(
        low, ev["execute_horizon"], ev["temporal_ensemble"], ev["ensemble_k"], device=ev["device"], members=members
    )
    stepper = encoder = emb = None
    if spec.high == ORACLE_HIGH:
        stepper = OracleHighLevel(cfg)
    elif spec.high is not None:
        from bihil.embed.stage import high_level_encoder_id, image_encoder

        model, high = load_high_level(cfg, spec.high)
        stepper = HighLevelStepper(model, high, float(cfg["sim"]["camera"]["rate_hz"]), ev["device"])
        encoder = image_encoder(dict(cfg))
        if encoder.encoder_id != high_level_encoder_id(cfg):
            raise ValueError(
                f"eval {variant}: the high level was trained on {high_level_encoder_id(cfg)} embeddings, the embed "
                f"config builds {encoder.encoder_id}"
            )
    if low.variant.instruction:
        from bihil.embed.stage import instruction_embeddings

        emb = instruction_embeddings(cfg, DatasetLayout.from_config(cfg))
    return HierarchicalPolicy(
        variant,
        runner,
        stepper,
        encoder,
        [s["instruction"] for s in task["subtasks"]],
        emb,
        list(task["cameras"]),
    )


def make_policy(cfg: Mapping[str, Any], variant: str) -> EvalPolicy:
    """The policy of an evaluation variant (`eval.variants`)."""
    from bihil.eval.schedule import HierarchySchedule

    spec = get_variant(variant)
    if spec.kind == "oracle":
        sched = HierarchySchedule.from_config(cfg)
        return OraclePolicy(cfg, sched.low_every, int(cfg["eval"]["oracle_offset"]))
    if spec.kind == "hold":
        return HoldPolicy()
    return load_trained(cfg, variant)
