"""Where the raw and processed datasets live and what their columns are called (docs/contracts.md).

Every data stage imports its paths and column names from here, so the contract has one spelling."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bihil.paths import resolve

# Bump when the layout or the meaning of a column of the converted tables changes: conversion re-runs
# every episode whose row in `episodes.parquet` carries another version.
SCHEMA_VERSION = 1

JOINT_QUANTITIES = ("position", "velocity", "effort")

# episodes.parquet: the recording's metadata keys (contracts.md) plus these three.
EPISODE_METADATA_KEYS = (
    "episode_id", "task", "configuration", "seed", "joint_rate_hz", "camera_rate_hz", "cameras", "arms",
    "joint_names", "duration_s", "n_joint_samples", "n_frames", "subtasks_completed", "success", "profile",
    "software_version", "image_width", "image_height",
)  # fmt: skip
EPISODE_ID = "episode_id"
SOURCE_FILE = "source_file"
SOURCE_SHA256 = "source_sha256"
SCHEMA_VERSION_COL = "schema_version"

# joints/<episode_id>.parquet and frames/<episode_id>.parquet
T_NS = "t_ns"  # int64, ns from the episode start
T = "t"  # float64, s from the episode start
CAMERA = "camera"
FRAME_INDEX = "frame_index"
JPEG = "jpeg"
FRAME_COLUMNS = (CAMERA, FRAME_INDEX, T_NS, T, JPEG)

# annotations.parquet
ANNOTATION_COLUMNS = ("episode_id", "segment", "subtask_index", "instruction", "start_s", "end_s")


def joint_column(arm: str, quantity: str) -> str:
    """`<arm>_<quantity>`: a fixed-size list of float32, one per joint of the arm. The arm is a recording's
    arm name (its metadata's `arms`) with `/` spelled `_`: `leader_position` for a unimanual task,
    `left_follower_effort` for the bimanual arm `left/follower`."""
    if quantity not in JOINT_QUANTITIES:
        raise ValueError(f"unknown joint quantity {quantity!r}; expected one of {JOINT_QUANTITIES}")
    if not arm or arm.startswith("/") or arm.endswith("/"):
        raise ValueError(f"arm name {arm!r}: expected e.g. 'leader' or 'left/follower'")
    return f"{arm.replace('/', '_')}_{quantity}"


def mcap_name(episode_id: str) -> str:
    return f"{episode_id}.mcap"


def episode_id_from_mcap(path: Path) -> str:
    return Path(path).name.removesuffix(".mcap")


@dataclass(frozen=True)
class DatasetLayout:
    """The raw and processed folders of one task and the files in them."""

    task: str
    raw_dir: Path  # data/raw/<task>
    processed_dir: Path  # data/processed/<task>

    @classmethod
    def from_config(cls, cfg: Any) -> DatasetLayout:
        """From the full config (a plain dict as tasks get it, or a DictConfig)."""
        paths, task = _get(cfg, "paths"), _get(_get(cfg, "task"), "name")
        return cls(
            task=task,
            raw_dir=resolve(_get(paths, "raw_dir")) / task,
            processed_dir=resolve(_get(paths, "processed_dir")) / task,
        )

    # raw
    def mcap_path(self, episode_id: str) -> Path:
        return self.raw_dir / mcap_name(episode_id)

    def annotations_csv_path(self, episode_id: str) -> Path:
        return self.raw_dir / f"{episode_id}.annotations.csv"

    def mcap_files(self) -> list[Path]:
        """The recordings of the task, sorted; temporaries (dot-names, see bihil.atomic) excluded."""
        if not self.raw_dir.is_dir():
            return []
        return sorted(p for p in self.raw_dir.glob("*.mcap") if not p.name.startswith("."))

    # processed
    @property
    def episodes_path(self) -> Path:
        return self.processed_dir / "episodes.parquet"

    @property
    def joints_dir(self) -> Path:
        return self.processed_dir / "joints"

    @property
    def frames_dir(self) -> Path:
        return self.processed_dir / "frames"

    def joints_path(self, episode_id: str) -> Path:
        return self.joints_dir / f"{episode_id}.parquet"

    def frames_path(self, episode_id: str) -> Path:
        return self.frames_dir / f"{episode_id}.parquet"

    @property
    def annotations_path(self) -> Path:
        return self.processed_dir / "annotations.parquet"

    @property
    def dabi_dir(self) -> Path:
        return self.processed_dir / "dabi"

    def embeddings_dir(self, encoder_id: str) -> Path:
        return self.processed_dir / "embeddings" / encoder_id


def _get(obj: Any, key: str) -> Any:
    return obj[key] if isinstance(obj, dict) else getattr(obj, key)


FOLLOWER, LEADER = "follower", "leader"


def follower_leader_arms(arms: list[str] | tuple[str, ...], where: str = "dataset") -> tuple[list[str], list[str]]:
    """The recording's followers and their leaders, pair by pair in the order of `arms` (a recording's
    metadata `arms`): `(["follower"], ["leader"])` for a unimanual task, `(["left/follower",
    "right/follower"], ["left/leader", "right/leader"])` for a bimanual one. The low level's state is the
    followers' joints in this order and its action the leaders'; every pair needs both arms."""
    pairs: list[str] = []
    roles: dict[str, set[str]] = {}
    for arm in arms:
        pair, _, role = str(arm).rpartition("/")
        if role not in (FOLLOWER, LEADER):
            raise ValueError(f"{where}: arm {arm!r} is neither a leader nor a follower (arms: {list(arms)})")
        if pair not in roles:
            pairs.append(pair)
            roles[pair] = set()
        roles[pair].add(role)
    incomplete = [p or "(unimanual)" for p in pairs if roles[p] != {FOLLOWER, LEADER}]
    if not pairs or incomplete:
        raise ValueError(
            f"{where}: pair(s) {incomplete or ['(none)']} lack a leader or a follower (arms: {list(arms)})"
        )

    def name(pair: str, role: str) -> str:
        return f"{pair}/{role}" if pair else role

    return [name(p, FOLLOWER) for p in pairs], [name(p, LEADER) for p in pairs]
