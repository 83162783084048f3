"""The embed stage over a task's processed dataset: every episode's frames, the task's instructions.

What the flow (`flows/embed.py`) calls; each function takes the full config as a plain dict."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np

from bihil.data.layout import DatasetLayout
from bihil.embed.cache import (
    embed_episode,
    embed_instructions,
    frame_cache_path,
    load_instruction_embeddings,
    write_manifest,
)
from bihil.embed.encoders import ImageEncoder, TextEncoder, image_encoder_id, text_encoder_id
from bihil.paths import resolve


def list_episodes(layout: DatasetLayout) -> list[str]:
    """Episodes that have a frames table, sorted; temporaries (dot-names, see bihil.atomic) excluded."""
    if not layout.frames_dir.is_dir():
        return []
    return sorted(p.stem for p in layout.frames_dir.glob("*.parquet") if not p.name.startswith("."))


def image_encoder(cfg: dict[str, Any]) -> ImageEncoder:
    return ImageEncoder.from_config(cfg["embed"], resolve(cfg["paths"]["processed_dir"]))


def high_level_encoder_id(cfg: Mapping[str, Any]) -> str:
    """The frame embeddings the high level reads: `high.encoder_id`, or the embed section's image encoder's."""
    if cfg["high"].get("encoder_id"):
        return str(cfg["high"]["encoder_id"])
    return image_encoder_id(cfg["embed"])


def instruction_embeddings(cfg: Mapping[str, Any], layout: DatasetLayout) -> dict[str, np.ndarray]:
    """{instruction: embedding} the low level reads, from the cache (`low.encoder_id`, else the embed section's
    text encoder)."""
    encoder_id = cfg["low"]["encoder_id"] or text_encoder_id(cfg["embed"])
    return load_instruction_embeddings(layout.processed_dir, encoder_id)


def embed_frames_for_config(
    cfg: dict[str, Any], episode_ids: list[str] | None = None, show_progress: bool = True
) -> dict[str, Any]:
    """Embed the frames of `episode_ids` (default: every converted episode) with the configured image
    encoder; returns what was computed and reused, per episode and in total."""
    layout = DatasetLayout.from_config(cfg)
    episodes = list(episode_ids) if episode_ids is not None else list_episodes(layout)
    if not episodes:
        raise FileNotFoundError(f"{layout.frames_dir}: no frames tables to embed; run the convert stage first")
    emb_cfg = cfg["embed"]
    encoder = image_encoder(cfg)
    write_manifest(layout.processed_dir, encoder)
    results, t0 = [], time.perf_counter()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(
        TextColumn("embed {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        disable=not show_progress,
        transient=True,
    ) as bar:
        for ep in episodes:
            frames = layout.frames_path(ep)
            if not frames.is_file():
                raise FileNotFoundError(f"{frames}: no frames table for episode {ep!r}")
            job = bar.add_task(ep, total=None)
            res = embed_episode(
                frames,
                frame_cache_path(layout.processed_dir, encoder.encoder_id, ep),
                encoder,
                stride=int(emb_cfg["frame_stride"]),
                read_chunk=int(emb_cfg["read_chunk"]),
                progress=lambda n, job=job: bar.advance(job, n),
            )
            results.append(asdict(res))
    seconds = time.perf_counter() - t0
    computed = sum(r["computed"] for r in results)
    return {
        "encoder_id": encoder.encoder_id,
        "key": encoder.key,
        "episodes": results,
        "frames": sum(r["n_frames"] for r in results),
        "computed": computed,
        "reused": sum(r["reused"] for r in results),
        "seconds": seconds,
        "images_per_s": computed / seconds if computed and seconds > 0 else 0.0,
    }


def embed_instructions_for_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """Embed every subtask instruction of the task with the configured text encoder."""
    layout = DatasetLayout.from_config(cfg)
    encoder = TextEncoder.from_config(cfg["embed"])
    write_manifest(layout.processed_dir, encoder)
    instructions = [s["instruction"] for s in cfg["task"]["subtasks"]]
    res = embed_instructions(layout.processed_dir, encoder, instructions)
    return {"encoder_id": encoder.encoder_id, "key": encoder.key, **asdict(res)}
