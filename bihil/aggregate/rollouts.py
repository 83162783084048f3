"""One rollout of the aggregate stage: the trained system on a seed of the aggregate stream, the frames its
high level saw (embedded by its own frozen encoder) and their labels from the simulator's subtask checks.

    round_jobs(cfg, variant, system, r) -> [RolloutJob]   round r's rollouts (seeds checked)
    rollout_batches(cfg, jobs) -> [[RolloutJob]]          what one worker runs in lockstep (`eval.lockstep`)
    collect_rollouts(cfg, jobs, paths) -> [dict]          run them together (worker side), write each .npz
    collect_rollout(cfg, job, path) -> dict               run one, write its .npz, summarise
    load_rollout(path) -> dict                            read one back (a bad file: an error naming it)
    to_series(rollout, ...) -> EpisodeSeries | None       what the high level trains on

The labels are what `OracleHighLevel` gives at that frame: the command moves on a demonstration's lag after
the subtask's check passed (the annotated segments end after the check, when the operator has let go), the
SPR is the time in the subtask over the demonstration's duration of it (the scripted demonstration of the
same seed, run without cameras). A real robot has no subtask checks; a person marking subtask boundaries in
the rollout videos, as the annotate stage imports them for the demonstrations, would stand in for them."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bihil.eval.policies import (
    EvalPolicy,
    LeaderCommand,
    OracleHighLevel,
    PrivilegedObservation,
    RobotObservation,
    TrainedHighLevel,
    TrialSetup,
    embed_frames,
    the_setup,
)
from bihil.policy.high_level import follower_state, uses_state
from bihil.seeds import check_unused, rollout_seed, training_seeds
from bihil.train.high_level_dataset import EpisodeSeries

# Arrays of a rollout file, each indexed by kept frame (every embed.frame_stride-th camera frame).
ARRAYS = ("t", "n_completed", "embeddings", "subtask", "spr", "t_in")
# The follower's state at each kept frame, one array per recorded quantity (frames, joints): for a high level
# with `high.state_quantities`. Files written before these existed lack them (and serve images-only levels).
FOLLOWER_PREFIX = "follower_"
FORMAT = 1


@dataclass(frozen=True)
class RolloutJob:
    variant: str  # the high-level variant being aggregated
    system: str  # the evaluated system it belongs to (bihil.variants.SYSTEMS): its low level drives
    round_index: int  # 1-based; the rollout runs round r - 1's high level (0: train_high's)
    configuration: str
    index: int  # rollout index within the configuration, over all rounds
    seed: int


def with_rounds(cfg: Mapping[str, Any], rounds: int) -> dict[str, Any]:
    """A copy of the config whose `aggregate.rounds` is `rounds`: its evaluation loads that round's high level."""
    return {**cfg, "aggregate": {**cfg["aggregate"], "rounds": int(rounds)}}


def round_jobs(cfg: Mapping[str, Any], variant: str, system: str, round_index: int) -> list[RolloutJob]:
    """Round r's rollouts: indices (r-1)*n .. r*n-1 of every configuration of the task. A seed that a
    recording or one of the system's evaluation trials uses is refused: the rollouts must be new states."""
    from bihil.eval.closed_loop import trial_plan

    n = int(cfg["aggregate"]["rollouts_per_configuration"])
    taken = [(training_seeds(cfg), "a recording"), ({t.seed for t in trial_plan(cfg, system)}, "an evaluation trial")]
    jobs = []
    for ci, conf in enumerate(cfg["task"]["configurations"]):
        for i in range((round_index - 1) * n, round_index * n):
            seed = rollout_seed(cfg, ci, i)
            check_unused(seed, f"aggregate: rollout {conf}/{i}", taken, "aggregate.seed_stream")
            jobs.append(RolloutJob(variant, system, round_index, conf, i, seed))
    return jobs


class FrameRecorder(EvalPolicy):
    """A trained hierarchical policy, unchanged, that also keeps what its high level would see at every
    `stride`-th camera frame: (t, subtasks completed, the frames' embeddings by the high level's encoder).
    Rendering here changes nothing in the rollout: the frames are rendered once per step and the policy's
    own query at that step reuses them. The recorder is the referee's, so it reads the simulator's view; the
    policy it wraps is handed the robot's observation only."""

    needs_images = True
    privileged = True

    def __init__(self, policy: EvalPolicy, stride: int):
        high = getattr(policy, "high", None)
        if not isinstance(high, TrainedHighLevel) or policy.privileged:
            raise ValueError(f"aggregate: system {getattr(policy, 'name', policy)} has no trained high level")
        if stride < 1:
            raise ValueError(f"aggregate: frame stride {stride} must be >= 1")
        self.policy, self.encoder, self.stride = policy, high.encoder, int(stride)
        self.force = policy.force
        self.seen: list[tuple[float, int, np.ndarray]] = []
        self.follower: list[dict[str, np.ndarray]] = []  # the robot's follower state at each kept frame

    def reset(self, setup: TrialSetup | None) -> None:
        the_setup(setup, "aggregate frame recorder")
        self.seen, self.follower = [], []
        self.policy.reset(None)

    def high_tick(self, obs: PrivilegedObservation):
        return self.policy.high_tick(obs.robot)

    def low_tick(self, obs: PrivilegedObservation) -> LeaderCommand:
        return FrameRecorder.low_ticks([self], [obs])[0]

    def close(self) -> None:
        self.policy.close()

    # Several rollouts in lockstep (bihil/eval/lockstep.py): the kept frames of every rollout embedded in
    # one encoder call, the wrapped policies ticked together.

    def fork(self) -> FrameRecorder:
        return FrameRecorder(self.policy.fork(), self.stride)

    @classmethod
    def high_ticks(cls, recorders, obs):
        inner = [r.policy for r in recorders]
        return type(inner[0]).high_ticks(inner, [o.robot for o in obs])

    @classmethod
    def low_ticks(cls, recorders, obs) -> list[LeaderCommand]:
        keep = [i for i, (r, o) in enumerate(zip(recorders, obs, strict=True)) if o.robot.frame_index % r.stride == 0]
        if keep:
            embs = embed_frames(recorders[0].encoder, [obs[i].robot.frames for i in keep])
            for i, emb in zip(keep, embs, strict=True):
                recorders[i].seen.append((obs[i].robot.t, obs[i].n_completed, emb))
                fol = obs[i].robot.follower
                recorders[i].follower.append({q: np.array(v, np.float32).reshape(-1) for q, v in fol.items()})
        inner = [r.policy for r in recorders]
        return type(inner[0]).low_ticks(inner, [o.robot for o in obs])


def oracle_labels(
    oracle: OracleHighLevel, times: Sequence[float], n_completed: Sequence[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(subtask, SPR, time in the subtask over the demonstration's duration of it) at each kept frame, as
    the oracle high level (timing already set, `reset` or `set_timing`) reads the simulator's checks."""
    subtask, spr, t_in = [], [], []
    start, current = 0.0, 0
    for t, done in zip(times, n_completed, strict=True):
        state = oracle.tick(PrivilegedObservation(RobotObservation(float(t), 0, 0, 0, {}, None), int(done)))
        if state.subtask_index != current:
            start, current = float(t), state.subtask_index
        subtask.append(state.subtask_index)
        spr.append(state.spr)
        t_in.append((float(t) - start) / oracle.duration[state.subtask_index])
    return np.array(subtask, np.int64), np.array(spr, np.float32), np.array(t_in, np.float32)


def rollout_batches(cfg: Mapping[str, Any], jobs: Sequence[RolloutJob]) -> list[list[RolloutJob]]:
    """The jobs cut into what one worker runs in lockstep: `eval.lockstep` rollouts of one system and round."""
    from bihil.eval.lockstep import lockstep_batches, lockstep_size

    return lockstep_batches(jobs, lockstep_size(cfg), key=lambda j: (j.variant, j.system, j.round_index))


def collect_rollout(cfg: Mapping[str, Any], job: RolloutJob, path: str | Path) -> dict[str, Any]:
    """Run the job's rollout, label its frames, write them to `path` (.npz, atomically); its summary."""
    return collect_rollouts(cfg, [job], [path])[0]


def collect_rollouts(
    cfg: Mapping[str, Any], jobs: Sequence[RolloutJob], paths: Sequence[str | Path]
) -> list[dict[str, Any]]:
    """Rollouts of one system and round in lockstep (one batched forward a tick), each labelled and written
    as `collect_rollout` writes it."""
    from bihil.eval.closed_loop import TrialSpec, run_rollouts
    from bihil.eval.stage import policies_for

    if len({(j.system, j.round_index) for j in jobs}) != 1 or len(paths) != len(jobs):
        raise ValueError(f"aggregate: rollouts in lockstep share one system and round, one path each: {list(jobs)}")
    job0 = jobs[0]
    prev = with_rounds(cfg, job0.round_index - 1)
    stride = int(cfg["embed"]["frame_stride"])
    recorders = [FrameRecorder(p, stride) for p in policies_for(prev, job0.system, len(jobs))]
    trials = [TrialSpec(j.system, j.configuration, j.index, j.seed) for j in jobs]
    rollouts = run_rollouts(prev, recorders, trials)
    return [_write_collected(cfg, j, r, rec, p) for j, r, rec, p in zip(jobs, rollouts, recorders, paths, strict=True)]


def _write_collected(cfg: Mapping[str, Any], job: RolloutJob, r, recorder: FrameRecorder, path) -> dict[str, Any]:
    if len(recorder.seen) == 0:
        raise RuntimeError(f"aggregate: rollout {job.configuration}/{job.index} kept no frames")
    oracle = OracleHighLevel(cfg)
    oracle.reset(TrialSetup(job.configuration, job.seed))  # the scripted demonstration of this seed, for its timing
    times = np.array([t for t, _, _ in recorder.seen], np.float64)
    done = np.array([n for _, n, _ in recorder.seen], np.int64)
    subtask, spr, t_in = oracle_labels(oracle, times, done)
    summary = {
        **asdict(job),
        "n_completed_end": r.n_completed,
        "n_subtasks": r.n_subtasks,
        "end": r.end,
        "success": r.success,
        "sim_s": round(r.sim_s, 3),
        "wall_s": round(r.wall_s, 3),
        "n_frames": len(times),
    }
    arrays = {"t": times, "n_completed": done, "subtask": subtask, "spr": spr, "t_in": t_in,
              "embeddings": np.stack([e for _, _, e in recorder.seen]).astype(np.float32)}  # fmt: skip
    for q in recorder.follower[0] if recorder.follower else ():
        arrays[FOLLOWER_PREFIX + q] = np.stack([f[q] for f in recorder.follower])
    write_rollout(path, arrays, summary)
    return {**summary, "path": str(path)}


def write_rollout(path: str | Path, arrays: Mapping[str, np.ndarray], summary: Mapping[str, Any]) -> None:
    """One rollout file (.npz): the `ARRAYS` (and any `follower_<quantity>` arrays) and the summary as JSON;
    written under a temporary name first."""
    from bihil.atomic import atomic_path

    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: rollout arrays {missing} missing")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        keep = [*ARRAYS, *(k for k in arrays if k.startswith(FOLLOWER_PREFIX))]
        np.savez(
            f, **{k: np.asarray(arrays[k]) for k in keep}, meta=np.array(json.dumps({"format": FORMAT, **summary}))
        )


def load_rollout(path: str | Path) -> dict[str, Any]:
    """A rollout file back: its arrays and its summary (`meta`). A file that is not one is an error that
    names it and what is wrong."""
    import zipfile

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"{path}: not a readable rollout file ({err}); delete it to collect it again") from err
    missing = [k for k in (*ARRAYS, "meta") if k not in data]
    if missing:
        raise ValueError(f"{path}: rollout file lacks {missing}; delete it to collect it again")
    meta = json.loads(str(data.pop("meta")))
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: rollout format {meta.get('format')}, expected {FORMAT}")
    n = len(data["t"])
    bad = [k for k in (*ARRAYS, *(k for k in data if k.startswith(FOLLOWER_PREFIX))) if len(data[k]) != n]
    if n == 0 or bad:
        raise ValueError(f"{path}: {n} frames, but {bad or 'none'} of other lengths")
    if data["embeddings"].ndim != 3:
        raise ValueError(f"{path}: embeddings of shape {data['embeddings'].shape}, expected (frames, cameras, dim)")
    return {**data, "meta": meta}


def to_series(
    rollout: Mapping[str, Any],
    stall_factor: float,
    min_frames: int,
    frame_rate_hz: float,
    high: Mapping[str, Any] | None = None,
) -> EpisodeSeries | None:
    """The rollout up to the first frame whose time in its subtask passes `stall_factor` times the
    demonstration's duration of that subtask (the arm is stuck from there on), as a high-level training
    episode; None when fewer than `min_frames` frames are left. With `high.state_quantities` the episode
    carries the follower's state too."""
    over = np.flatnonzero(np.asarray(rollout["t_in"]) > stall_factor)
    n = int(over[0]) if len(over) else len(rollout["t"])
    if n < min_frames:
        return None
    meta = rollout["meta"]
    name = f"rollout_r{meta['round_index']}_{meta['configuration']}_{meta['index']:03d}"
    state = None
    if high is not None and uses_state(high):
        have = {
            k[len(FOLLOWER_PREFIX) :]: np.asarray(v)[:n] for k, v in rollout.items() if k.startswith(FOLLOWER_PREFIX)
        }
        if not have:
            raise ValueError(
                f"aggregate: rollout {name} holds no follower state (collected before it was recorded), which "
                "high.state_quantities needs; delete the round's rollouts to collect them again"
            )
        state = follower_state(have, high, f"aggregate: rollout {name}")
    return EpisodeSeries(
        name,
        np.asarray(rollout["embeddings"][:n], np.float32),
        np.asarray(rollout["subtask"][:n], np.int64),
        np.asarray(rollout["spr"][:n], np.float32),
        float(frame_rate_hz),
        str(meta["configuration"]),
        state,
    )
