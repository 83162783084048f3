"""What a stopped stage had finished and what it had not, read from what is on disk (for `bihil.interrupt`).

Each reporter looks only at final names (a temporary is never counted), so what it calls finished is what a
rerun keeps: recordings whose MCAP and annotation file are in place, episodes whose joint and frame tables
are current, training steps of the last checkpoint."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

SHOWN = 6  # episode ids listed per line before "... (+n more)"


def _ids(ids: list[str]) -> str:
    return ", ".join(ids[:SHOWN]) + (f" (+{len(ids) - SHOWN} more)" if len(ids) > SHOWN else "")


def record_progress(cfg: Mapping[str, Any]) -> str:
    from bihil.annotation_csv import ANNOTATION_SUFFIX
    from bihil.data.layout import DatasetLayout
    from bihil.seeds import episode_id

    layout = DatasetLayout.from_config(cfg)
    ids = [episode_id(cfg["task"]["name"], i) for i in range(int(cfg["n_episodes"]))]
    done = [e for e in ids if layout.mcap_path(e).is_file() and (layout.raw_dir / f"{e}{ANNOTATION_SUFFIX}").is_file()]
    todo = [e for e in ids if e not in done]
    return f"Recorded {len(done)} of {len(ids)} episodes" + (f"; not recorded: {_ids(todo)}." if todo else ".")


def convert_progress(cfg: Mapping[str, Any]) -> str:
    from bihil.data.convert import file_sha256, read_episode_rows, recovered_row
    from bihil.data.layout import EPISODE_ID, SOURCE_SHA256, DatasetLayout, episode_id_from_mcap

    layout = DatasetLayout.from_config(cfg)
    rows = {str(r[EPISODE_ID]): r for r in read_episode_rows(layout.episodes_path)}
    done, todo = [], []
    for f in layout.mcap_files():
        ep, sha = episode_id_from_mcap(f), file_sha256(f)
        in_table = ep in rows and rows[ep].get(SOURCE_SHA256) == sha and layout.joints_path(ep).is_file()
        (done if in_table or recovered_row(layout, f, sha) is not None else todo).append(ep)
    return f"Converted {len(done)} of {len(done) + len(todo)} recordings" + (
        f"; not converted: {_ids(todo)}." if todo else "."
    )


def train_progress(cfg: Mapping[str, Any], since: float) -> str:
    """The training run dirs written since `since` (time.time()) and the last checkpoint's step of each."""
    from bihil.paths import resolve
    from bihil.policy.checkpoints import LAST, checkpoint_step

    root = resolve(cfg["paths"]["runs_dir"]) / cfg["task"]["name"]
    parts = []
    for level in ("high", "low"):
        total = int(cfg[level]["schedule"]["steps"])
        for run_dir in sorted(p for p in (root / level).glob("*") if p.is_dir()):
            ckpts = run_dir / "checkpoints"
            files = list(ckpts.glob("*.pt")) if ckpts.is_dir() else []
            if not files or max(f.stat().st_mtime for f in files) < since:
                if run_dir.stat().st_mtime >= since:
                    parts.append(f"{level}/{run_dir.name}: no checkpoint yet (starts from step 0)")
                continue
            where = f"step {checkpoint_step(ckpts / LAST)} of {total}" if (ckpts / LAST).exists() else "none yet"
            parts.append(f"{level}/{run_dir.name}: last checkpoint at {where}")
    if not parts:
        return "No training checkpoint was written."
    return "Training: " + "; ".join(parts) + " (a rerun continues from there)."


def for_stage(stage: str, cfg: Mapping[str, Any]) -> Callable[[], str] | None:
    """The reporter of a stage flow (flows/<stage>.py), or None for a stage without one."""
    since = time.time()
    reporters: dict[str, Callable[[], str]] = {
        "record": lambda: record_progress(cfg),
        "convert": lambda: convert_progress(cfg),
        "train": lambda: train_progress(cfg, since),
    }
    return reporters.get(Path(stage).stem)
