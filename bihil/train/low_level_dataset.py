"""Training samples of the low-level policy from the DABI table (`bihil/data/dabi.py`, docs/contracts.md).

One sample per (copy, step), every `sample_stride`-th step: the images of every camera at the step's
frame (`frames/<parent_episode>.parquet`, JPEG, shared by the ten copies), the followers' aligned state
(angle, velocity[, torque]) as input, the leaders' states at steps t + action_offset ... of the same copy
as the target chunk (past the copy's end: the last state repeated, marked `is_pad`), the SigLIP embedding
of the step's instruction and its SPR level (`spr_bin`). Steps the DABI table marks `excluded` (a failed try
of the demonstrator's) are never targets: inside a chunk they are marked `is_pad` like the padding, and a
step whose first target is excluded is no sample (what follows the try, the retry, is learned).

Every arm pair of the recording (the DABI metadata's `arms`, `bihil.data.layout.follower_leader_arms`) is in
the state and the action, quantity by quantity: [angles of every follower, velocities of every follower,
torques of every follower], pairs in the recording's order; one pair for balls, two (2 x 7 joints) for the
bimanual tasks. The action is laid out the same over the leaders."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset

from bihil.data.layout import CAMERA, FRAME_INDEX, JPEG, DatasetLayout, follower_leader_arms, joint_column
from bihil.policy.low_level import QUANTITIES_FORCE, QUANTITIES_NO_FORCE, NormStats, get_variant

UNIMANUAL_ARMS = ("leader", "follower")  # a table without `arms` metadata (a unimanual recording)
ROW_COLUMNS = ("copy_id", "parent_episode", "step", "frame_index", "instruction", "spr_bin")


class LowLevelDataError(ValueError):
    """DABI / frame data the low-level dataset cannot use (the message names the file)."""


class FrameStore:
    """JPEG bytes of every camera frame, loaded per episode on first use and decoded per sample.

    Holding the compressed bytes (not decoded pixels) keeps a 60 s, 2-camera episode at tens of MB."""

    def __init__(self, frames_path: Any, cameras: Sequence[str]):
        self._path_of = frames_path  # episode_id -> Path
        self.cameras = list(cameras)
        self._episodes: dict[str, dict[str, tuple[np.ndarray, pa.BinaryArray]]] = {}

    def _load(self, episode: str) -> dict[str, tuple[np.ndarray, pa.BinaryArray]]:
        path = Path(self._path_of(episode))
        if not path.is_file():
            raise LowLevelDataError(f"{path}: frames of episode {episode} not found (run the convert stage)")
        table = pq.read_table(path, columns=[CAMERA, FRAME_INDEX, JPEG])
        out = {}
        for cam in self.cameras:
            sub = table.filter(pc.equal(table[CAMERA], cam))
            if sub.num_rows == 0:
                raise LowLevelDataError(f"{path}: no frames of camera {cam!r}")
            fi = sub[FRAME_INDEX].to_numpy()
            order = np.argsort(fi, kind="stable")
            lookup = np.full(int(fi.max()) + 1, -1, dtype=np.int64)
            lookup[fi[order]] = np.arange(len(fi))
            out[cam] = (lookup, sub[JPEG].combine_chunks().take(pa.array(order)))
        return out

    def image(self, episode: str, camera: str, frame_index: int) -> np.ndarray:
        """RGB uint8 (H, W, 3)."""
        from bihil.data.images import decode_jpeg

        if episode not in self._episodes:
            self._episodes[episode] = self._load(episode)
        lookup, jpegs = self._episodes[episode][camera]
        pos = lookup[frame_index] if 0 <= frame_index < len(lookup) else -1
        if pos < 0:
            raise LowLevelDataError(f"{self._path_of(episode)}: camera {camera!r} has no frame {frame_index}")
        img, why = decode_jpeg(jpegs[int(pos)].as_py())
        if img is None:
            raise LowLevelDataError(f"{self._path_of(episode)}: camera {camera!r} frame {frame_index}: {why}")
        return img

    def __getstate__(self) -> dict[str, Any]:  # DataLoader workers load their own copies
        return {**self.__dict__, "_episodes": {}}


def joint_arrays(table: pa.Table, arms: Sequence[str], quantities: Sequence[str], where: str) -> dict[str, np.ndarray]:
    """{quantity: (rows, joints)}: each quantity the joints of `arms` in order (a `RobotObservation.follower`'s
    layout, row by row)."""
    out = {}
    for q in quantities:
        cols = []
        for arm in arms:
            name = joint_column(arm, q)
            if name not in table.column_names:
                raise LowLevelDataError(f"{where}: table has no column {name!r}")
            col = table[name].combine_chunks()
            n_joint = col.type.list_size if pa.types.is_fixed_size_list(col.type) else None
            flat = pc.list_flatten(col).to_numpy(zero_copy_only=False).astype(np.float32)
            n_joint = n_joint or len(flat) // max(len(col), 1)
            cols.append(flat.reshape(len(col), n_joint))
        out[q] = np.concatenate(cols, axis=1)
        if not np.all(np.isfinite(out[q])):
            bad = np.argwhere(~np.isfinite(out[q]))[0]
            raise LowLevelDataError(f"{where}: non-finite {'/'.join(arms)} {q} at row {int(bad[0])}")
    return out


def _matrix(table: pa.Table, arms: Sequence[str], quantities: Sequence[str], where: str) -> np.ndarray:
    """(rows, joints x quantities): quantity by quantity, each the joints of `arms` in order."""
    return np.concatenate(list(joint_arrays(table, arms, quantities, where).values()), axis=1)


@dataclass
class DatasetInfo:
    cameras: list[str]
    n_joints: int
    quantities: list[str]
    image_height: int
    image_width: int
    instruction_dim: int


class LowLevelDataset(Dataset):
    """Samples of the DABI rows in `table` (already one split). Items are dicts of tensors:
    `images` (C, 3, H, W) uint8, `state` (S,), `actions` (chunk, A), `is_pad` (chunk,) bool,
    `spr_level` () long, and `instruction` (D,) for variants with an instruction."""

    def __init__(
        self,
        table: pa.Table,
        frames: FrameStore,
        variant: str,
        chunk_size: int,
        action_offset: int = 1,
        instruction_embeddings: Mapping[str, np.ndarray] | None = None,
        sample_stride: int = 1,
        where: str = "DABI table",
        arms: Sequence[str] = UNIMANUAL_ARMS,
    ):
        missing = [c for c in ROW_COLUMNS if c not in table.column_names]
        if missing:
            raise LowLevelDataError(f"{where}: missing column(s) {missing}")
        if table.num_rows == 0:
            raise LowLevelDataError(f"{where}: no rows")
        if chunk_size <= 0 or sample_stride <= 0 or action_offset < 0:
            raise ValueError(f"low: chunk_size {chunk_size}, sample_stride {sample_stride} must be positive")
        v = get_variant(variant)
        self.variant = v
        self.quantities = list(QUANTITIES_FORCE if v.force else QUANTITIES_NO_FORCE)
        self.frames = frames
        self.chunk_size, self.action_offset = chunk_size, action_offset
        try:
            self.followers, self.leaders = follower_leader_arms(arms, where)
        except ValueError as err:
            raise LowLevelDataError(str(err)) from err
        self.state = _matrix(table, self.followers, self.quantities, where)
        self.leader = _matrix(table, self.leaders, self.quantities, where)
        self.n_joints = self.state.shape[1] // len(self.quantities)
        if self.leader.shape[1] != self.state.shape[1]:
            raise LowLevelDataError(
                f"{where}: the leaders {self.leaders} have {self.leader.shape[1]} values, the followers "
                f"{self.followers} {self.state.shape[1]}"
            )

        copies = table["copy_id"].combine_chunks().cast(pa.string()).to_numpy(zero_copy_only=False)
        step = table["step"].to_numpy()
        # Rows must run copy by copy, step by step (dabi.py writes them so); a chunk never crosses copies.
        new_copy = np.r_[True, copies[1:] != copies[:-1]]
        if np.any(~new_copy & (np.diff(step, prepend=step[0] - 1) != 1)):
            raise LowLevelDataError(f"{where}: rows of a copy are not consecutive steps")
        starts = np.flatnonzero(new_copy)
        if len(np.unique(copies[starts])) != len(starts):
            raise LowLevelDataError(f"{where}: the rows of a copy are not contiguous")
        ends = np.r_[starts[1:], len(copies)]
        self.copy_end = np.repeat(ends, ends - starts)
        self.parent = table["parent_episode"].combine_chunks().cast(pa.string()).to_numpy(zero_copy_only=False)
        self.frame_index = table["frame_index"].to_numpy().astype(np.int64)
        self.spr_bin = table["spr_bin"].to_numpy().astype(np.int64)
        # A table written before the column existed has no excluded steps.
        n = table.num_rows
        self.excluded = (
            table["excluded"].to_numpy(zero_copy_only=False).astype(bool)
            if "excluded" in table.column_names
            else np.zeros(n, dtype=bool)
        )
        rows = np.flatnonzero(step % sample_stride == 0)
        first = np.minimum(rows + action_offset, self.copy_end[rows] - 1)
        self.rows = rows[~self.excluded[first]]
        if len(self.rows) == 0:
            raise LowLevelDataError(f"{where}: every sample's first target is an excluded step")

        self.instruction = None
        self.instruction_texts: list[str] = []  # code -> the instruction it stands for
        self.instruction_dim = 0
        if v.instruction:
            if not instruction_embeddings:
                raise LowLevelDataError(f"{where}: variant {variant} needs instruction embeddings; none given")
            codes = table["instruction"].combine_chunks().cast(pa.string()).dictionary_encode()
            vocab = codes.dictionary.to_pylist()
            unknown = sorted(set(vocab) - set(instruction_embeddings))
            if unknown:
                raise LowLevelDataError(f"{where}: no embedding for instruction(s) {unknown[:3]} (run the embed stage)")
            self.instruction_texts = vocab
            self.instruction_table = np.stack([np.asarray(instruction_embeddings[n], np.float32) for n in vocab])
            self.instruction = codes.indices.to_numpy().astype(np.int64)
            self.instruction_dim = self.instruction_table.shape[1]

    def __len__(self) -> int:
        return len(self.rows)

    def instructions(self) -> np.ndarray:
        """(len(self),) the instruction text of every sample (empty strings for a variant without one)."""
        if self.instruction is None:
            return np.full(len(self.rows), "", dtype=object)
        return np.asarray(self.instruction_texts, dtype=object)[self.instruction[self.rows]]

    def info(self) -> DatasetInfo:
        img = self.images(int(self.rows[0]))
        return DatasetInfo(
            list(self.frames.cameras),
            self.n_joints,
            self.quantities,
            int(img.shape[2]),
            int(img.shape[3]),
            self.instruction_dim,
        )

    def images(self, i: int) -> torch.Tensor:
        ep, fi = str(self.parent[i]), int(self.frame_index[i])
        imgs = [self.frames.image(ep, cam, fi) for cam in self.frames.cameras]
        return torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous()

    def chunk_indices(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row indices of the target chunk of each row in `rows` ((n, chunk), past the copy's end: its last
        row) and which of them are no target: padding, or an excluded step."""
        idx = rows[:, None] + self.action_offset + np.arange(self.chunk_size)[None]
        end = self.copy_end[rows][:, None]
        idx_in = np.minimum(idx, end - 1)
        return idx_in, (idx >= end) | self.excluded[idx_in]

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i = int(self.rows[k])
        idx, is_pad = (a[0] for a in self.chunk_indices(np.array([i])))
        item = {
            "images": self.images(i),
            "state": torch.from_numpy(self.state[i]),
            "actions": torch.from_numpy(self.leader[idx]),
            "is_pad": torch.from_numpy(is_pad),
            "spr_level": torch.tensor(self.spr_bin[i]),
        }
        if self.instruction is not None:
            item["instruction"] = torch.from_numpy(self.instruction_table[self.instruction[i]])
        return item

    def norm_stats(self, std_floor: float, relative_position: bool = False, max_rows: int = 20_000) -> NormStats:
        """Mean / std of the follower state over every row (the training split) and of the targets as the
        model predicts them: the leader state, or with `relative_position` the chunk's leader angles minus
        the follower's angle at the sample (over every chunk offset of up to `max_rows` evenly spread
        samples: enough for a mean and a std, and it bounds the memory)."""

        def ms(m: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
            m64 = m.astype(np.float64)
            mean, std = m64.mean(0), np.maximum(m64.std(0), std_floor)
            return torch.from_numpy(mean.astype(np.float32)), torch.from_numpy(std.astype(np.float32))

        sm, ss = ms(self.state)
        if not relative_position:
            am, as_ = ms(self.leader)
            return NormStats(sm, ss, am, as_)
        rows = self.rows
        if len(rows) > max_rows:
            rows = rows[np.linspace(0, len(rows) - 1, max_rows).round().astype(int)]
        targets = self.leader[self.chunk_indices(rows)[0]]  # (rows, chunk, A)
        j = self.n_joints
        targets[..., :j] -= self.state[rows][:, None, :j]
        am, as_ = ms(targets.reshape(-1, targets.shape[-1]))
        return NormStats(sm, ss, am, as_)


def load_split(
    layout: DatasetLayout,
    split: str,
    low: Mapping[str, Any],
    instruction_embeddings: Mapping[str, np.ndarray] | None,
    sample_stride: int,
) -> LowLevelDataset:
    """The low-level dataset of one split ("train" / "val") of `layout`'s DABI table."""
    from bihil.data.dabi import read_dabi, read_meta
    from bihil.data.splits import split_episode_ids

    meta = read_meta(layout)
    if not meta:
        raise LowLevelDataError(f"{layout.dabi_dir}: no DABI table (run the augment stage)")
    table = read_dabi(layout, split_episode_ids(layout, split))
    return LowLevelDataset(
        table,
        FrameStore(layout.frames_path, meta["cameras"]),
        str(low["variant"]),
        int(low["chunk_size"]),
        int(low["action_offset"]),
        instruction_embeddings,
        sample_stride,
        where=f"{layout.dabi_dir} ({split} split)",
        arms=meta.get("arms") or UNIMANUAL_ARMS,
    )
