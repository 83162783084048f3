"""Train/validation split of the DABI table by parent episode, never by copy: the ten copies of a demo are
near-duplicates, so a copy in each split would leak the demo into validation.

The draw is seeded (`seed`) and stratified by an episode-table column (`data.split.balance_by`, default the
task configuration): episodes are shuffled within each configuration and taken round-robin across them, so
the validation set differs by at most one episode between configurations. Episodes the recording marks
unsuccessful are in neither split (`data.split.exclude_failed`), listed as `failed` in `dabi/splits.json`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bihil.atomic import atomic_write_text
from bihil.data.dabi import read_meta
from bihil.data.layout import DatasetLayout

SPLITS_NAME = "splits.json"


class SplitError(ValueError):
    pass


def n_val_episodes(n: int, split_cfg: dict[str, Any]) -> int:
    """round(val_fraction * n), at least min_val_episodes, always leaving one training episode."""
    if n < 2:
        return 0
    want = max(round(float(split_cfg["val_fraction"]) * n), int(split_cfg["min_val_episodes"]))
    return min(want, n - 1)


def failed_episodes(episodes: dict[str, dict[str, Any]], split_cfg: dict[str, Any]) -> list[str]:
    """The episodes the split leaves out: those marked `success: false`, unless `exclude_failed` is off."""
    if not split_cfg.get("exclude_failed", True):
        return []
    return sorted(e for e, info in episodes.items() if info.get("success") is False)


def split_episodes(episodes: dict[str, dict[str, Any]], split_cfg: dict[str, Any], seed: int) -> dict[str, list[str]]:
    """`{"train": [...], "val": [...]}` of episode ids (each sorted), failed episodes in neither."""
    failed = failed_episodes(episodes, split_cfg)
    if failed and len(failed) == len(episodes):
        raise SplitError(
            f"every episode ({len(failed)}) is marked unsuccessful: nothing to train on "
            "(data.split.exclude_failed=false keeps them)"
        )
    episodes = {e: info for e, info in episodes.items() if e not in {*failed}}
    ids = list(episodes)
    explicit = list(split_cfg.get("val_episodes") or [])
    if explicit:
        unknown = [e for e in explicit if e not in episodes]
        if unknown:
            marked = set(unknown) & {*failed}
            why = " (marked unsuccessful: data.split.exclude_failed=false keeps them)" if marked else ""
            raise SplitError(f"data.split.val_episodes names unknown episode(s) {unknown}{why}")
        val = set(explicit)
    else:
        key = split_cfg.get("balance_by") or ""
        groups: dict[str, list[str]] = {}
        for ep in ids:
            if key and key not in episodes[ep]:
                raise SplitError(f"data.split.balance_by: the episode table has no column {key!r}")
            groups.setdefault(str(episodes[ep][key]) if key else "", []).append(ep)
        rng = np.random.default_rng(seed)
        names = sorted(groups)
        names = [names[i] for i in rng.permutation(len(names))]
        queues = [[sorted(groups[g])[i] for i in rng.permutation(len(groups[g]))] for g in names]
        order = [q[i] for i in range(max(map(len, queues), default=0)) for q in queues if i < len(q)]
        val = set(order[: n_val_episodes(len(ids), split_cfg)])
    return {"train": sorted(e for e in ids if e not in val), "val": sorted(val)}


def splits_path(layout: DatasetLayout) -> Path:
    return layout.dabi_dir / SPLITS_NAME


def write_splits(cfg: dict[str, Any]) -> Path:
    """Split the DABI table's parent episodes and write `dabi/splits.json` (episodes and their copies)."""
    layout = DatasetLayout.from_config(cfg)
    meta = read_meta(layout)
    if not meta:
        raise SplitError(f"{layout.dabi_dir}: no DABI table to split; run the augment stage first")
    entries = meta["episodes"]
    split = split_episodes(entries, cfg["data"]["split"], int(cfg["seed"]))
    doc = {
        "by": "parent_episode",
        "balance_by": cfg["data"]["split"]["balance_by"],
        "seed": int(cfg["seed"]),
        "episodes": split,
        "failed": failed_episodes(entries, cfg["data"]["split"]),
        "copies": {name: [c for ep in eps for c in entries[ep]["copies"]] for name, eps in split.items()},
    }
    out = splits_path(layout)
    atomic_write_text(out, json.dumps(doc, indent=2))
    return out


def read_splits(layout: DatasetLayout) -> dict[str, Any]:
    path = splits_path(layout)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no split; run the augment stage first")
    return json.loads(path.read_text())


def split_episode_ids(layout: DatasetLayout, split: str) -> list[str]:
    """The parent episodes of one split ("train" / "val") in `dabi/splits.json`."""
    splits = read_splits(layout)
    if split not in splits["episodes"]:
        raise KeyError(f"unknown split {split!r}; {splits_path(layout)} has {sorted(splits['episodes'])}")
    return list(splits["episodes"][split])
