"""Training of the high-level policy on the shared loop (`bihil.train.loop.fit`).

    train_high_level(cfg, train_episodes, val_episodes)   any `EpisodeSeries` (synthetic or recorded)
    train_high_level_from_dataset(cfg)                    the processed dataset: labels + embedding cache

Validation is the offline rollout over held-out episodes at 1 Hz with the policy's own memory (what
inference does), so `val/cmd_acc`, `val/spr_mae`, `val/kf_recall`... are closed-memory figures, not
teacher-forced ones. The end of a run logs one plot per held-out episode (PNG, into the run directory
and MLflow) and the final model as an MLflow model (pt2, `HighLevelExport`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bihil.embed.stage import high_level_encoder_id
from bihil.policy.high_level import (
    HighLevelPolicy,
    LossWeights,
    export_module,
    follower_state,
    high_level_loss,
    uses_state,
    variant_name,
    with_variant,
)
from bihil.runs_layout import HIGH, RunsLayout
from bihil.train.high_level_dataset import EpisodeSeries, HighLevelWindowDataset
from bihil.train.high_level_rollout import plot_rollout, rollout_episodes, rollout_metrics
from bihil.train.loop import FitResult, fit, logged, mark_logged

STAGE = "high"


@dataclass
class HighLevelResult:
    model: HighLevelPolicy
    variant: str
    metrics: dict[str, float]  # held-out rollout metrics of the final model (no `val/` prefix)
    fit: FitResult
    kf_pos_weight: float
    plots: list[Path] = field(default_factory=list)
    run_id: str | None = None


def default_run_dir(cfg: Mapping[str, Any], variant: str) -> Path:
    return RunsLayout.from_config(cfg).train_dir(HIGH, variant)


def build_model(high: Mapping[str, Any], example: EpisodeSeries, n_subtasks: int) -> HighLevelPolicy:
    n_cameras, emb_dim = example.embeddings.shape[1:]
    state_dim = 0
    if uses_state(high):
        if example.state is None:
            raise ValueError(f"high_level: high.state_quantities, but episode {example.episode_id} has no state")
        state_dim = int(example.state.shape[1])
    return HighLevelPolicy.from_config(
        high, emb_dim=emb_dim, n_cameras=n_cameras, n_subtasks=n_subtasks, state_dim=state_dim
    )


def state_stats(episodes: Sequence[EpisodeSeries], std_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean / std (at least `std_floor`) of the training episodes' follower state."""
    flat = np.concatenate([ep.state for ep in episodes if ep.state is not None])
    return flat.mean(0), np.maximum(flat.std(0), float(std_floor))


def embedding_scale(episodes: Sequence[EpisodeSeries]) -> torch.Tensor:
    """Per-dimension std of the training embeddings (D,): the unit of `high.emb_noise`."""
    flat = np.concatenate([ep.embeddings.reshape(-1, ep.embeddings.shape[-1]) for ep in episodes])
    return torch.from_numpy(flat.std(0).astype(np.float32))


def make_loss_fn(weights: LossWeights, noise_std: torch.Tensor | None = None):
    """The shared loop's loss. With `noise_std` (D,), training batches get fresh Gaussian noise on every
    input embedding: frames recur in many windows, and without it the model can learn a frame's fixed
    details by heart (seen on synthetic data: held-out keyframes missed that training ones were not)."""

    def loss_fn(model: torch.nn.Module, batch: dict[str, torch.Tensor]):
        window, memory = batch["window"], batch.get("memory")
        if noise_std is not None and model.training:
            std = noise_std.to(window.device)
            window = window + torch.randn_like(window) * std
            if memory is not None:
                memory = memory + torch.randn_like(memory) * std
        out = model(window, memory, batch.get("memory_mask"), batch.get("state"))
        total, parts = high_level_loss(out, batch, weights)
        parts.pop("loss")  # fit logs the total as train/loss
        return total, parts

    return loss_fn


def make_val_fn(high: Mapping[str, Any], episodes: Sequence[EpisodeSeries]):
    def val_fn(model: HighLevelPolicy) -> dict[str, float]:
        device = str(next(model.parameters()).device)
        metrics = rollout_metrics(rollout_episodes(model, high, episodes, device), high["kf_tolerance_s"])
        return {f"val/{k}": v for k, v in metrics.items() if not math.isnan(v)}

    return val_fn


def _plain(tree: Any) -> Any:
    """Nested dicts / lists of primitives only (what a weights_only checkpoint may hold)."""
    if isinstance(tree, Mapping):
        return {str(k): _plain(v) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return [_plain(v) for v in tree]
    return tree


def load_high_level(path: str | Path, which: str = "last") -> tuple[HighLevelPolicy, dict[str, Any]]:
    """A trained policy (eval mode) from a run directory (`which`: last | best) or a checkpoint file, and
    the checkpoint's extras: `high` (the config section it trained with: the stepper's memory settings),
    `subtask_names`, `kf_pos_weight`, `hparams`."""
    from bihil.policy.checkpoints import BEST, LAST, checkpoint_dir, load_checkpoint

    path = Path(path)
    if path.is_dir():
        path = checkpoint_dir(path) / {"last": LAST, "best": BEST}[which]
    state = load_checkpoint(path)
    extra = state.get("extra", {})
    if "hparams" not in extra:
        raise ValueError(f"{path}: not a high-level policy checkpoint (no hparams in its extras)")
    model = HighLevelPolicy(**extra["hparams"])
    model.load_state_dict(state["model"])
    return model.eval(), extra


def _check_labels(episodes: Sequence[EpisodeSeries], n_subtasks: int, what: str) -> None:
    for ep in episodes:
        if ep.subtask.min() < 0 or ep.subtask.max() >= n_subtasks:
            raise ValueError(
                f"high_level: {what} episode {ep.episode_id} has subtask indices outside [0, {n_subtasks})"
            )


def train_high_level(
    cfg: Mapping[str, Any],
    train_episodes: Sequence[EpisodeSeries],
    val_episodes: Sequence[EpisodeSeries],
    *,
    subtask_names: Sequence[str] | None = None,
    run_dir: str | Path | None = None,
    run_name: str | None = None,
    track: bool = True,
    plot: bool = True,
) -> HighLevelResult:
    """Train one high-level variant (`cfg["high"]` switches) and evaluate it on `val_episodes`.

    `cfg` is the full plain config (`bihil.config.to_dict`); with `track`, an MLflow run in the task's
    experiment (nested under an active run) gets the config, the metrics, the plots and the model."""
    high = cfg["high"]
    if not val_episodes:
        raise ValueError("high_level: no held-out episodes to validate on")
    names = list(subtask_names or [s["name"] for s in cfg["task"]["subtasks"]])
    _check_labels(train_episodes, len(names), "training")
    _check_labels(val_episodes, len(names), "held-out")
    variant = variant_name(high["use_keyframes"], high["use_spr"])
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(cfg, variant)

    torch.manual_seed(int(cfg["seed"]))  # the initial weights; fit seeds the rest
    data = HighLevelWindowDataset(train_episodes, high, noise=True)
    model = build_model(high, train_episodes[0], len(names))
    if model.state_dim:
        model.set_state_stats(*state_stats(train_episodes, high["state_std_floor"]))
    pos_weight = float(high["kf_pos_weight"]) if high["kf_pos_weight"] is not None else data.kf_pos_weight()
    weights = LossWeights.from_config(high, pos_weight)
    noise_std = embedding_scale(train_episodes) * float(high["emb_noise"]) if high["emb_noise"] > 0 else None
    optimizer = torch.optim.Adam(model.parameters(), lr=float(high["lr"]))
    params = {
        "high.variant": variant,
        "high.kf_pos_weight_used": pos_weight,
        "high.n_train_samples": len(data),
        "high.train_episodes": ",".join(ep.episode_id for ep in train_episodes),
        "high.val_episodes": ",".join(ep.episode_id for ep in val_episodes),
    }

    def run(active) -> HighLevelResult:
        if active is not None:
            import mlflow

            mlflow.log_params({k: str(v) for k, v in params.items()})
        res = fit(
            model,
            make_loss_fn(weights, noise_std),
            data,
            optimizer,
            high["schedule"],
            cfg["train"],
            run_dir,
            val_fn=make_val_fn(high, val_episodes),
            export=lambda m: (export_module(m), export_module(m).example_inputs()),
            model_name=f"high_{variant}",
            extra_state=lambda: {
                "kf_pos_weight": pos_weight,
                "subtask_names": names,
                "hparams": dict(model.hparams),
                "high": _plain(high),
            },
        )
        model.eval()
        device = str(next(model.parameters()).device)
        rollouts = rollout_episodes(model, high, val_episodes, device)
        metrics = rollout_metrics(rollouts, high["kf_tolerance_s"])
        plots = []
        if plot:
            seen: set[str] = set()
            for r in rollouts:  # one figure per episode: its phase-0 rollout
                if r.episode_id in seen:
                    continue
                seen.add(r.episode_id)
                path = plot_rollout(r, names, run_dir / "plots" / f"{r.episode_id}.png", f"{r.episode_id} ({variant})")
                plots.append(path)
        if active is not None and not (res.nothing_new and logged(run_dir, "final", res.step)):
            import mlflow  # a no-op rerun of a finished run logs nothing new

            mlflow.log_metrics({f"final/{k}": v for k, v in metrics.items() if not math.isnan(v)}, step=res.step)
            for p in plots:
                mlflow.log_artifact(str(p), artifact_path="rollouts")
            mark_logged(run_dir, "final", res.step)
        return HighLevelResult(
            model=model,
            variant=variant,
            metrics=metrics,
            fit=res,
            kf_pos_weight=pos_weight,
            plots=plots,
            run_id=active.info.run_id if active is not None else None,
        )

    if not track:
        return run(None)
    from bihil.tracking import start_run

    tags = {"stage": STAGE, "variant": variant}
    with start_run(cfg, run_name or f"high-{variant}", tags=tags, run_dir=run_dir) as active:
        return run(active)


# --- real recordings ---


def load_episode_series(
    processed_task_dir: str | Path,
    encoder_id: str,
    episode_id: str,
    cameras: Sequence[str],
    labels: Any,
    camera_rate_hz: float,
    configuration: str = "",
    high: Mapping[str, Any] | None = None,
    arms: Sequence[str] = ("leader", "follower"),
    layout: Any = None,
) -> EpisodeSeries:
    """One recorded episode: cached frame embeddings of `cameras` (config order) with its labels.

    `labels` holds the episode's rows of `labels.parquet` (`step`, `subtask_index`, `spr`; a step is a frame
    index at the camera rate). The frames kept are those every camera has an embedding of; they must be
    every k-th frame from 0 (`embed.frame_stride` = k), and the series then runs at camera_rate / k. With
    `high.state_quantities`, the followers' state (of `arms`, the recording's) at each kept frame is loaded
    too: the last joint sample at or before the frame's time (`joints/` and `frames/` of `layout`, the
    dataset's `DatasetLayout`)."""
    from bihil.embed.cache import load_frame_embeddings

    where = f"{processed_task_dir}: episode {episode_id}"
    emb = load_frame_embeddings(processed_task_dir, encoder_id, episode_id)
    missing = [c for c in cameras if c not in emb]
    if missing:
        raise ValueError(f"{where}: no {encoder_id} embeddings of cameras {missing} (has {sorted(emb)})")
    step = labels["step"].to_numpy().astype(np.int64)
    order = np.argsort(step)
    step = step[order]
    if len(step) == 0 or step[0] != 0 or np.any(np.diff(step) != 1):
        raise ValueError(f"{where}: label steps must run 0..n-1 without gaps")
    common = set(step.tolist())
    for cam in cameras:
        common &= set(np.asarray(emb[cam][0]).tolist())
    frames = np.array(sorted(common), dtype=np.int64)
    if len(frames) < 2 or frames[0] != 0:
        raise ValueError(f"{where}: frame 0 and a second frame need {encoder_id} embeddings of every camera")
    k = int(frames[1] - frames[0])
    if np.any(np.diff(frames) != k):
        raise ValueError(f"{where}: embedded frames are not every {k}-th frame (gaps in the cache?)")
    per_cam = []
    for cam in cameras:
        idx, e = emb[cam]
        per_cam.append(np.asarray(e)[np.searchsorted(np.asarray(idx), frames)])
    state = None
    if high is not None and uses_state(high):
        if layout is None:
            raise ValueError(f"{where}: high.state_quantities needs the dataset's layout to read the joints")
        state = frame_follower_state(layout, episode_id, cameras[0], frames, arms, high)
    return EpisodeSeries(
        episode_id=episode_id,
        embeddings=np.stack(per_cam, axis=1).astype(np.float32),
        subtask=labels["subtask_index"].to_numpy()[order][frames].astype(np.int64),
        spr=labels["spr"].to_numpy()[order][frames].astype(np.float32),
        frame_rate_hz=float(camera_rate_hz) / k,
        configuration=configuration,
        state=state,
    )


def frame_follower_state(
    layout: Any,
    episode_id: str,
    camera: str,
    frames: np.ndarray,
    arms: Sequence[str],
    high: Mapping[str, Any],
) -> np.ndarray:
    """(len(frames), S): `follower_state` at each of `camera`'s `frames`, from the last joint sample at or
    before the frame's time stamp (what the robot's state estimate held when the frame was taken)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from bihil.data.layout import CAMERA, FRAME_INDEX, T_NS, follower_leader_arms, joint_column
    from bihil.train.low_level_dataset import joint_arrays

    jpath, fpath = layout.joints_path(episode_id), layout.frames_path(episode_id)
    followers = follower_leader_arms(list(arms), str(jpath))[0]
    quantities = list(high["state_quantities"])
    columns = [T_NS, *(joint_column(a, q) for q in quantities for a in followers)]
    try:
        joints = pq.read_table(jpath, columns=columns)
        ftab = pq.read_table(fpath, columns=[CAMERA, FRAME_INDEX, T_NS])
    except (OSError, KeyError, ValueError) as err:  # a missing file or column
        raise ValueError(f"{jpath} / {fpath}: the follower state for high.state_quantities ({err})") from err
    ftab = ftab.filter(pc.equal(ftab[CAMERA].cast("string"), camera))
    fidx, ft = ftab[FRAME_INDEX].to_numpy(), ftab[T_NS].to_numpy()
    pos = np.searchsorted(fidx, frames) if np.all(np.diff(fidx) > 0) else None
    if pos is None or np.any(pos >= len(fidx)) or np.any(fidx[np.minimum(pos, len(fidx) - 1)] != frames):
        raise ValueError(f"{fpath}: camera {camera!r} lacks some of the embedded frames (or is out of order)")
    jt = joints[T_NS].to_numpy()
    rows = np.clip(np.searchsorted(jt, ft[pos], side="right") - 1, 0, len(jt) - 1)
    per_q = joint_arrays(joints, followers, quantities, str(jpath))
    return follower_state({q: v[rows] for q, v in per_q.items()}, high, str(jpath))


def load_dataset_episodes(
    cfg: Mapping[str, Any], encoder_id: str | None = None
) -> tuple[list[EpisodeSeries], list[EpisodeSeries]]:
    """(train, held-out) parent episodes of the processed dataset, split as `dabi/splits.json` says."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from bihil.data.episodes import read_episodes
    from bihil.data.labels import labels_path
    from bihil.data.layout import DatasetLayout
    from bihil.data.splits import read_splits, splits_path

    layout = DatasetLayout.from_config(cfg)
    encoder_id = encoder_id or high_level_encoder_id(cfg)
    split = read_splits(layout).get("episodes", {})
    if not split.get("train") or not split.get("val"):
        raise ValueError(f"{splits_path(layout)}: needs non-empty 'train' and 'val' parent episodes")
    infos = read_episodes(layout.episodes_path)
    lpath = labels_path(layout)
    if not lpath.is_file():
        raise FileNotFoundError(f"{lpath}: no labels; run the label stage first")
    table = pq.read_table(lpath, columns=["episode_id", "step", "subtask_index", "spr"])
    ids = table["episode_id"].cast("string")
    out: dict[str, list[EpisodeSeries]] = {}
    for name in ("train", "val"):
        out[name] = []
        for ep in split[name]:
            if ep not in infos:
                raise ValueError(f"{layout.episodes_path}: split episode {ep} is not in the episode table")
            rows = table.filter(pc.equal(ids, ep))
            if rows.num_rows == 0:
                raise ValueError(f"{lpath}: no labels for episode {ep}")
            info = infos[ep]
            series = load_episode_series(
                layout.processed_dir, encoder_id, ep, list(cfg["task"]["cameras"]), rows,
                float(info["camera_rate_hz"]), str(info.get("configuration", "")),
                cfg["high"], info.get("arms") or ("leader", "follower"), layout,
            )  # fmt: skip
            out[name].append(series)
    return out["train"], out["val"]


def train_high_level_from_dataset(
    cfg: Mapping[str, Any],
    variant: str | None = None,
    encoder_id: str | None = None,
    run_dir: str | Path | None = None,
) -> HighLevelResult:
    """The real-data run: the labelled dataset's parent episodes with their cached frame embeddings, split
    by parent episode (`dabi/splits.json`), one variant (`VARIANTS`; None: as `cfg["high"]` says)."""
    if variant is not None:
        cfg = with_variant(cfg, variant)
    train, val = load_dataset_episodes(cfg, encoder_id)
    return train_high_level(cfg, train, val, run_dir=run_dir)
