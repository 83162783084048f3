"""Record demonstrations: simulate an episode, write its MCAP file and its annotation file.

Layout (docs/contracts.md): `<raw_dir>/<task>/<episode_id>.mcap` and, beside it,
`<episode_id>.annotations.csv`, what a person annotating the video would write."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np

import bihil.sim as bihil_sim
from bihil.annotation_csv import ANNOTATION_SUFFIX, write_csv  # noqa: F401 (ANNOTATION_SUFFIX: read here by tests and flows)
from bihil.paths import resolve
from bihil.record.reader import RecordingError, read_metadata
from bihil.record.writer import EpisodeRecording, write_episode_mcap
from bihil.seeds import episode_id  # noqa: F401 (read here by flows and tests)
from bihil.sim.episode import EpisodeResult, episode_seed, run_episode

NS = 1_000_000_000


@dataclass
class EpisodeSummary:
    episode_id: str
    configuration: str
    seed: int
    path: str
    duration_s: float
    subtasks_completed: int
    n_subtasks: int
    success: bool
    failure: str | None
    bytes: int
    wall_s: float
    skipped: bool = False  # an identical recording was already there
    retried: int = 0  # subtasks the operator tried again (sim.operator.retries)
    fumbled: int = 0  # subtasks whose first try the operator fumbled on purpose (sim.operator.fumble_prob)


def episode_plan(cfg: dict[str, Any], index: int) -> tuple[str, str, int]:
    """(episode id, configuration, seed) of episode `index`: configurations alternate."""
    confs = cfg["task"]["configurations"]
    return episode_id(cfg["task"]["name"], index), confs[index % len(confs)], episode_seed(int(cfg["seed"]), index)


def _sim_source_digest() -> str:
    """The simulator's own code and MJCF files: an edit to a scene, an arm, the controller or the operator makes
    a new recording."""
    root = Path(bihil_sim.__file__).parent
    h = hashlib.sha256()
    for path in sorted([*root.glob("*.py"), *root.glob("assets/*.xml")]):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def demo_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """The config a demonstration is simulated with: `sim.demo_position_jitter_m`, where set, as the objects'
    jitter (`sim.position_jitter_m`); the closed loop's worlds keep the task's."""
    jitter = cfg["sim"].get("demo_position_jitter_m")
    if jitter is None:
        return cfg
    if float(jitter) < 0:
        raise ValueError(f"sim.demo_position_jitter_m={jitter}: a jitter is at least 0 (null: the task's jitter)")
    return {**cfg, "sim": {**cfg["sim"], "position_jitter_m": float(jitter)}}


def recording_key(cfg: dict[str, Any], configuration: str, seed: int) -> str:
    """What determines a recording: the task, simulator config (as the demonstration is simulated) and code,
    configuration, seed and software version. An existing file with the same key is the same recording, so it is
    not recorded again; without a demonstrations' jitter the key is the one it was before that option existed."""
    sim = {k: v for k, v in demo_config(cfg)["sim"].items() if k != "demo_position_jitter_m"}
    payload = {
        "task": cfg["task"],
        "sim": sim,
        "configuration": configuration,
        "seed": seed,
        "version": version("bihil"),
        "sim_code": _sim_source_digest(),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def raw_task_dir(cfg: dict[str, Any]) -> Path:
    return resolve(cfg["paths"]["raw_dir"]) / cfg["task"]["name"]


def to_recording(cfg: dict[str, Any], result: EpisodeResult, key: str) -> EpisodeRecording:
    sim, task = cfg["sim"], cfg["task"]
    t_ns = np.round(result.t * NS).astype(np.int64)
    frame_ns = np.round(result.frame_t * NS).astype(np.int64)
    names = {arm: list(result.joint_names[arm]) for arm in result.joints}
    metadata = {
        "episode_id": result.episode_id,
        "task": task["name"],
        "configuration": result.configuration,
        "seed": result.seed,
        "joint_rate_hz": 1.0 / result.dt,
        "camera_rate_hz": float(sim["camera"]["rate_hz"]),
        "cameras": list(task["cameras"]),
        "arms": list(result.joints),
        "joint_names": names,
        "duration_s": float(result.t[-1]),
        "n_joint_samples": int(len(result.t)),
        "n_frames": {c: int(len(result.frame_t)) for c in task["cameras"]},
        "subtasks_completed": result.completed,
        "subtask_completed_at_s": [round(t, 3) for t in result.completed_at],
        "n_subtasks": len(task["subtasks"]),
        "success": result.failure is None and len(result.completed) == len(task["subtasks"]),
        "failure": result.failure,
        "profile": cfg["profile"],
        "software_version": version("bihil"),
        "image_width": int(sim["camera"]["width"]),
        "image_height": int(sim["camera"]["height"]),
        "recording_key": key,
        "scene": result.scene_facts,
        "effort": "RFOB reaction-torque estimate (N m; N for the gripper)",
    }
    if result.retried:  # only then: a recording without a retry is the same whether retries are on or off
        metadata["operator_retried"] = [name for name, _ in result.retried]
    if result.fumbled:
        metadata["operator_fumbled"] = [name for name, _ in result.fumbled]
    if result.excluded_s:  # the fumbled tries' moves: kept out of the low level's targets (docs/contracts.md)
        metadata["excluded_s"] = [[round(a, 3), round(b, 3)] for a, b in result.excluded_s]
    return EpisodeRecording(
        episode_id=result.episode_id,
        metadata=metadata,
        joint_names=names,
        joint_t_ns=t_ns,
        joints=result.joints,
        camera_t_ns={c: frame_ns for c in task["cameras"]},
        camera_jpeg=result.frames,
    )


def _existing(path: Path, key: str) -> dict[str, Any] | None:
    """The metadata of an existing, readable recording with the same key."""
    if not path.exists():
        return None
    try:
        meta = read_metadata(path)
    except RecordingError:
        return None
    return meta if meta.get("recording_key") == key else None


def record_episode(cfg: dict[str, Any], index: int) -> EpisodeSummary:
    """Simulate and write episode `index`, unless the same recording already exists."""
    ep_id, configuration, seed = episode_plan(cfg, index)
    out_dir = raw_task_dir(cfg)
    path = out_dir / f"{ep_id}.mcap"
    key = recording_key(cfg, configuration, seed)
    meta = _existing(path, key)
    if meta is not None and (out_dir / f"{ep_id}{ANNOTATION_SUFFIX}").exists():
        return EpisodeSummary(
            ep_id,
            configuration,
            seed,
            str(path),
            meta["duration_s"],
            len(meta["subtasks_completed"]),
            meta["n_subtasks"],
            meta["success"],
            meta["failure"],
            path.stat().st_size,
            0.0,
            skipped=True,
            retried=len(meta.get("operator_retried", [])),
            fumbled=len(meta.get("operator_fumbled", [])),
        )
    result = run_episode(demo_config(cfg), ep_id, configuration, seed)
    rec = to_recording(cfg, result, key)
    # The annotation first: the MCAP file is what marks the episode as recorded.
    spans = [(s.start_s, s.end_s, s.instruction) for s in result.spans]
    write_csv(out_dir / f"{ep_id}{ANNOTATION_SUFFIX}", ep_id, spans)
    size = write_episode_mcap(path, rec)
    return EpisodeSummary(
        ep_id,
        configuration,
        seed,
        str(path),
        float(result.t[-1]),
        len(result.completed),
        len(cfg["task"]["subtasks"]),
        rec.metadata["success"],
        result.failure,
        size,
        result.wall_s,
        retried=len(result.retried),
        fumbled=len(result.fumbled),
    )


def summary_table(summaries: list[EpisodeSummary]) -> dict[str, Any]:
    """Totals for the flow's report."""
    return {
        "episodes": len(summaries),
        "recorded": sum(not s.skipped for s in summaries),
        "skipped": sum(s.skipped for s in summaries),
        "successful": sum(s.success for s in summaries),
        "retried": sum(s.retried for s in summaries),
        "fumbled": sum(s.fumbled for s in summaries),
        "duration_s": round(sum(s.duration_s for s in summaries), 2),
        "bytes": sum(s.bytes for s in summaries),
        "rows": [asdict(s) for s in summaries],
    }
