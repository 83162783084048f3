"""Export a processed dataset to the LeRobot dataset format v3.0, so the demos work with that ecosystem.

    .venv/bin/python -m bihil.data.lerobot_export task=balls [hydra overrides...]

Layout written (LeRobot's `codebase_version` "v3.0": episodes concatenated into chunked files, relational
episode metadata):

    meta/info.json                                   schema, fps, path templates, totals
    meta/stats.json                                  per-feature min/max/mean/std/count
    meta/tasks.parquet                               task string (index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: length, tasks, data and video
                                                     offsets (dataset_from/to_index, videos/<key>/from/
                                                     to_timestamp), stats/<feature>/<stat>
    data/chunk-000/file-000.parquet                  one row per frame
    videos/observation.images.<camera>/chunk-000/file-000.mp4

Frames are at the camera rate (LeRobot has one fps per dataset). `observation.state` is the follower's
[position | velocity | effort] at the joint sample nearest each frame and `action` the leader's, so the
torques (RFOB efforts) travel in both; the 1 kHz stream between frames does not fit one fps and stays in
our own dataset (DABI uses it). Subtask annotations are carried as LeRobot tasks: every frame's
`task_index` is its subtask's instruction (the language a policy is conditioned on), and the extra
columns `subtask_index`, `spr`, `spr_bin`, `keyframe` hold our labels, and `excluded` marks the frames of a
recording's failed tries (its `excluded_s` spans, as the DABI copies mark them).

LeRobot itself does not install beside this project's CPU torch (it pins another torch with CUDA wheels,
torchvision and torchcodec), so `check_lerobot_v3` checks an export against the documented v3 layout
instead of LeRobot's loader."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import cv2
import imageio_ffmpeg
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from bihil.data.dabi import episode_labels, nearest_joint_index, read_frame_refs
from bihil.data.episodes import read_episodes
from bihil.data.labels import read_segments
from bihil.data.layout import CAMERA, FRAME_INDEX, JOINT_QUANTITIES, JPEG, T_NS, DatasetLayout, joint_column
from bihil.paths import resolve

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # LeRobot's default: files per chunk folder
DATA_FILES_SIZE_IN_MB = 100  # LeRobot's defaults for when a file rolls over (one file suffices here)
VIDEO_FILES_SIZE_IN_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_QUANTITY_SUFFIX = {"position": "pos", "velocity": "vel", "effort": "effort"}
IMAGE_STATS_FRAMES = 50  # frames per episode and camera sampled for image stats (LeRobot samples too)


class ExportError(ValueError):
    pass


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def _arms(info: dict[str, Any], role: str) -> list[str]:
    arms = [a for a in info["arms"] if a.endswith(role)]
    if not arms:
        raise ExportError(f"episode {info['episode_id']} has no {role} arm (arms: {info['arms']})")
    return arms


def _state_names(arms: list[str], joint_names: Any, joints: pa.Table) -> list[str]:
    """`<arm>.<joint>.pos|vel|effort`; joint names per arm (a dict, as the recorder writes them) or shared
    (a list), else `joint<i>` from the column width. A name the recorder prefixed with its arm
    (`left/follower/joint1`) loses the prefix: `left/follower.joint1.pos`, not `left/follower.left/follower/...`."""
    out = []
    for arm in arms:
        names = joint_names.get(arm) if isinstance(joint_names, dict) else joint_names
        width = joints[joint_column(arm, "position")].type.list_size
        names = list(names) if names and len(names) == width else [f"joint{i}" for i in range(width)]
        names = [j.removeprefix(f"{arm}/") for j in names]
        out += [f"{arm}.{j}.{_QUANTITY_SUFFIX[q]}" for q in JOINT_QUANTITIES for j in names]
    return out


def _stack(joints: pa.Table, arms: list[str], idx: np.ndarray) -> np.ndarray:
    """[n, arms x (position | velocity | effort) x joints] float32 at joint samples `idx`."""
    parts = []
    for arm in arms:
        for q in JOINT_QUANTITIES:
            col = joints[joint_column(arm, q)].combine_chunks()
            width = col.type.list_size
            parts.append(col.flatten().to_numpy().reshape(-1, width)[idx])
    return np.concatenate(parts, axis=1).astype(np.float32)


def _fixed_size_list(x: np.ndarray) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def _stats(x: np.ndarray) -> dict[str, list]:
    x = x.reshape(len(x), -1) if x.ndim > 1 else x[:, None]
    return {
        "min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(), "count": [int(len(x))],
    }  # fmt: skip


def _merge_stats(parts: list[dict[str, list]]) -> dict[str, list]:
    """Pooled stats of several episodes (means and variances weighted by count)."""
    n = np.array([p["count"][0] for p in parts], dtype=np.float64)
    mean = np.array([p["mean"] for p in parts])
    var = np.array([p["std"] for p in parts]) ** 2
    total = n.sum()
    mu = (n[:, None] * mean).sum(0) / total
    pooled = (n[:, None] * (var + (mean - mu) ** 2)).sum(0) / total
    return {
        "min": np.min([p["min"] for p in parts], 0).tolist(),
        "max": np.max([p["max"] for p in parts], 0).tolist(),
        "mean": mu.tolist(), "std": np.sqrt(pooled).tolist(), "count": [int(total)],
    }  # fmt: skip


def _image_stats(frames: list[np.ndarray]) -> dict[str, list]:
    """Per-channel stats of RGB frames in [0, 1], shaped (3, 1, 1) as LeRobot keeps them."""
    x = np.stack(frames).astype(np.float64) / 255.0  # n, h, w, 3
    ch = x.reshape(-1, 3)
    shape = lambda v: [[[float(c)]] for c in v]  # noqa: E731
    return {"min": shape(ch.min(0)), "max": shape(ch.max(0)), "mean": shape(ch.mean(0)),
            "std": shape(ch.std(0)), "count": [len(frames)]}  # fmt: skip


def _merge_image_stats(parts: list[dict[str, list]]) -> dict[str, list]:
    flat = [{k: (np.array(v).reshape(-1).tolist() if k != "count" else v) for k, v in p.items()} for p in parts]
    merged = _merge_stats(flat)
    return {k: ([[[c]] for c in v] if k != "count" else v) for k, v in merged.items()}


def _decode(jpeg: bytes, where: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ExportError(f"{where}: a frame's JPEG does not decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _video_info(path: Path, ecfg: dict[str, Any], fps: float, h: int, w: int) -> dict[str, Any]:
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    reader.close()
    return {
        "video.height": h, "video.width": w, "video.codec": meta.get("codec", ecfg["video_codec"]),
        "video.pix_fmt": ecfg["pix_fmt"], "video.is_depth_map": False, "video.fps": fps,
        "video.channels": 3, "has_audio": False,
    }  # fmt: skip


def export_lerobot(cfg: dict[str, Any], out_dir: Path) -> Path:
    """Write the LeRobot v3 dataset of the processed task dataset into `out_dir` (replaced atomically)."""
    layout = DatasetLayout.from_config(cfg)
    ecfg = cfg["data"]["export"]
    episodes = read_episodes(layout.episodes_path)
    if not episodes:
        raise ExportError(f"{layout.episodes_path}: no episodes to export")
    segments = read_segments(layout.annotations_path)
    first = next(iter(episodes.values()))
    cameras, fps = list(first["cameras"]), float(first["camera_rate_hz"])
    joint_names = first.get("joint_names")
    followers, leaders = _arms(first, "follower"), _arms(first, "leader")
    w, h = int(first["image_width"]), int(first["image_height"])
    if w % 2 or h % 2:
        raise ExportError(f"{layout.episodes_path}: {w}x{h} images; {ecfg['pix_fmt']} video needs even sizes")
    instructions = [s["instruction"] for s in cfg["task"]["subtasks"]]

    tmp = out_dir.with_name(f".{out_dir.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        writers = {}
        for cam in cameras:
            vpath = tmp / VIDEO_PATH.format(video_key=video_key(cam), chunk_index=0, file_index=0)
            vpath.parent.mkdir(parents=True, exist_ok=True)
            writers[cam] = imageio_ffmpeg.write_frames(
                str(vpath), (w, h), fps=fps, codec=ecfg["video_codec"], pix_fmt_out=ecfg["pix_fmt"],
                quality=None, macro_block_size=2,
                output_params=["-crf", str(ecfg["video_crf"]), "-g", str(ecfg["video_gop"])],
            )  # fmt: skip
            writers[cam].send(None)
        data_parts, ep_rows, ep_stats = [], [], []
        index = 0
        for ep_i, (ep, info) in enumerate(episodes.items()):
            if list(info["cameras"]) != cameras or float(info["camera_rate_hz"]) != fps:
                raise ExportError(f"{layout.episodes_path}: episode {ep} has other cameras or rate than {cameras}")
            if ep not in segments:
                raise ExportError(f"{layout.annotations_path}: episode {ep} has no annotations")
            fpath = layout.frames_path(ep)
            frame_index, frame_t_ns, frame_t = read_frame_refs(fpath, cameras, 0.5e9 / float(info["joint_rate_hz"]))
            joints = pq.read_table(layout.joints_path(ep))
            jidx = nearest_joint_index(frame_t_ns, joints[T_NS].to_numpy(), str(layout.joints_path(ep)))
            n = len(frame_index)
            # A recording's failed tries (`excluded_s`), frame by frame, as the DABI copies mark them.
            labels, excluded = episode_labels(frame_t, segments[ep], cfg["data"]["labels"], info, layout.episodes_path)
            state, action = _stack(joints, followers, jidx), _stack(joints, leaders, jidx)
            task_index = labels["subtask_index"].astype(np.int64)  # tasks are the subtask instructions
            frames = pq.read_table(fpath, columns=[CAMERA, FRAME_INDEX, JPEG])
            stats = {"observation.state": _stats(state), "action": _stats(action)}
            for cam in cameras:
                sub = frames.filter(pc.equal(frames[CAMERA], cam))
                by_index = dict(zip(sub[FRAME_INDEX].to_pylist(), sub[JPEG].to_pylist(), strict=True))
                sample = set(np.linspace(0, n - 1, min(n, IMAGE_STATS_FRAMES)).astype(int).tolist())
                sampled = []
                for i, fi in enumerate(frame_index.tolist()):
                    rgb = _decode(by_index[fi], f"{fpath} camera {cam} frame {fi}")
                    writers[cam].send(np.ascontiguousarray(rgb))
                    if i in sample:
                        sampled.append(rgb)
                stats[video_key(cam)] = _image_stats(sampled)
            ts = (np.arange(n) / fps).astype(np.float32)  # exactly on the fps grid, as LeRobot checks
            cols = {
                "observation.state": _fixed_size_list(state),
                "action": _fixed_size_list(action),
                "timestamp": pa.array(ts), "frame_index": pa.array(np.arange(n), pa.int64()),
                "episode_index": pa.array(np.full(n, ep_i), pa.int64()),
                "index": pa.array(np.arange(index, index + n), pa.int64()),
                "task_index": pa.array(task_index, pa.int64()),
                "subtask_index": pa.array(labels["subtask_index"], pa.int64()),
                "spr": pa.array(labels["spr"], pa.float32()),
                "spr_bin": pa.array(labels["spr_bin"], pa.int64()),
                "keyframe": pa.array(labels["keyframe"], pa.bool_()),
                "excluded": pa.array(excluded, pa.bool_()),
            }  # fmt: skip
            data_parts.append(pa.table(cols))
            for key in ("timestamp", "frame_index", "episode_index", "index", "task_index",
                        "subtask_index", "spr", "spr_bin"):  # fmt: skip
                stats[key] = _stats(cols[key].to_numpy().astype(np.float64))
            stats["keyframe"] = _stats(labels["keyframe"].astype(np.float64))
            stats["excluded"] = _stats(excluded.astype(np.float64))
            ep_tasks = [instructions[i] for i in dict.fromkeys(task_index.tolist())]
            row: dict[str, Any] = {
                "episode_index": ep_i, "tasks": ep_tasks, "length": n,
                "data/chunk_index": 0, "data/file_index": 0,
                "dataset_from_index": index, "dataset_to_index": index + n,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "bihil/episode_id": ep, "bihil/configuration": str(info["configuration"]),
            }  # fmt: skip
            start = index  # all episodes share file-000: its video time runs on from episode to episode
            for cam in cameras:
                row[f"videos/{video_key(cam)}/chunk_index"] = 0
                row[f"videos/{video_key(cam)}/file_index"] = 0
                row[f"videos/{video_key(cam)}/from_timestamp"] = start / fps
                row[f"videos/{video_key(cam)}/to_timestamp"] = (start + n) / fps
            ep_rows.append(row)
            ep_stats.append(stats)
            index += n
        for wr in writers.values():
            wr.close()

        data = pa.concat_tables(data_parts)
        (tmp / DATA_PATH.format(chunk_index=0, file_index=0)).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(data, tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        for row, stats in zip(ep_rows, ep_stats, strict=True):
            for feat, st in stats.items():
                for name, value in st.items():
                    row[f"stats/{feat}/{name}"] = value
        epath = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        epath.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(ep_rows), epath)
        used = sorted(set(data["task_index"].to_pylist()))
        tasks = pd.DataFrame({"task_index": used}, index=pd.Index([instructions[i] for i in used], name="task"))
        tasks.to_parquet(tmp / "meta" / "tasks.parquet")
        stats_all = {
            feat: (_merge_image_stats if feat.startswith("observation.images.") else _merge_stats)(
                [s[feat] for s in ep_stats]
            )
            for feat in ep_stats[0]
        }
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats_all, indent=2))
        vlen = state.shape[1]

        def feat(dtype: str, shape: list[int], names: Any = None) -> dict[str, Any]:
            return {"dtype": dtype, "shape": shape, "names": names, "fps": fps}

        features: dict[str, Any] = {
            "observation.state": feat("float32", [vlen], _state_names(followers, joint_names, joints)),
            "action": feat("float32", [action.shape[1]], _state_names(leaders, joint_names, joints)),
        }
        for cam in cameras:
            vpath = tmp / VIDEO_PATH.format(video_key=video_key(cam), chunk_index=0, file_index=0)
            features[video_key(cam)] = {
                "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                "info": _video_info(vpath, ecfg, fps, h, w),
            }  # fmt: skip
        features |= {
            "timestamp": feat("float32", [1]), "frame_index": feat("int64", [1]),
            "episode_index": feat("int64", [1]), "index": feat("int64", [1]),
            "task_index": feat("int64", [1]),
            "subtask_index": feat("int64", [1]), "spr": feat("float32", [1]), "spr_bin": feat("int64", [1]),
            "keyframe": feat("bool", [1]), "excluded": feat("bool", [1]),
        }  # fmt: skip
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ecfg["robot_type"],
            "total_episodes": len(ep_rows),
            "total_frames": index,
            "total_tasks": len(used),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": int(fps) if fps.is_integer() else fps,  # LeRobot writes an int
            "splits": {"train": f"0:{len(ep_rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": features,
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        problems = check_lerobot_v3(tmp)
        if problems:
            raise ExportError(f"{out_dir}: the export breaks the v3 layout: " + "; ".join(problems))
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _replace_dir(new: Path, target: Path) -> None:
    """Swap a finished directory into place (a rename each way, so no reader sees a half-written one)."""
    old = target.with_name(f".{target.name}.{os.getpid()}.old")
    if target.exists():
        os.replace(target, old)
    os.replace(new, target)
    shutil.rmtree(old, ignore_errors=True)


def check_lerobot_v3(root: str | Path) -> list[str]:
    """Problems of a dataset against LeRobot's documented v3.0 layout (empty: none found)."""
    root = Path(root)
    out: list[str] = []
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        return [f"meta/info.json: {e}"]
    if info.get("codebase_version") != CODEBASE_VERSION:
        out.append(f"codebase_version {info.get('codebase_version')!r} is not {CODEBASE_VERSION!r}")
    for key in (
        "fps",
        "features",
        "data_path",
        "video_path",
        "total_episodes",
        "total_frames",
        "total_tasks",
    ):
        if key not in info:
            out.append(f"meta/info.json lacks {key!r}")
    if out:
        return out
    features = info["features"]
    out += [f"feature {k!r} missing" for k in DEFAULT_FEATURES if k not in features]
    out += [f"feature name {k!r} has a '/'" for k in features if "/" in k]
    episodes = pq.read_table(root / EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pylist()
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    if tasks.index.name != "task" or "task_index" not in tasks.columns:
        out.append("meta/tasks.parquet must be indexed by 'task' with a 'task_index' column")
    data = pq.read_table(root / DATA_PATH.format(chunk_index=0, file_index=0))
    non_video = [k for k, f in features.items() if f["dtype"] != "video"]
    missing = [k for k in non_video if k not in data.column_names]
    if missing:
        out.append(f"data file lacks feature columns {missing}")
    if data.num_rows != info["total_frames"] or len(episodes) != info["total_episodes"]:
        out.append("totals in info.json disagree with the data and episode files")
    if len(tasks) != info["total_tasks"] or not set(data["task_index"].to_pylist()) <= set(tasks["task_index"]):
        out.append("task_index values are not all in meta/tasks.parquet")
    fps = float(info["fps"])
    ts, ep_col = data["timestamp"].to_numpy(), data["episode_index"].to_numpy()
    for e in episodes:
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        if hi - lo != e["length"] or not np.all(ep_col[lo:hi] == e["episode_index"]):
            out.append(f"episode {e['episode_index']}: dataset_from/to_index do not frame its rows")
            continue
        if np.abs(ts[lo:hi] - np.arange(hi - lo) / fps).max() > 1e-4:  # LeRobot's timestamp tolerance
            out.append(f"episode {e['episode_index']}: timestamps are off the {fps} fps grid")
        for k, f in features.items():
            if f["dtype"] != "video":
                continue
            span = e[f"videos/{k}/to_timestamp"] - e[f"videos/{k}/from_timestamp"]
            if abs(span - e["length"] / fps) > 1e-4:
                out.append(f"episode {e['episode_index']}: video {k} spans {span:.4f} s for {e['length']} frames")
    for k, f in features.items():
        if f["dtype"] == "video":
            vpath = root / info["video_path"].format(video_key=k, chunk_index=0, file_index=0)
            if not vpath.is_file():
                out.append(f"video {vpath.relative_to(root)} missing")
    return out


def export_dir(cfg: dict[str, Any]) -> Path:
    ecfg = cfg["data"]["export"]
    return resolve(ecfg["out_dir"]) if ecfg["out_dir"] else DatasetLayout.from_config(cfg).processed_dir / "lerobot"


def export_for_config(cfg: dict[str, Any]) -> Path:
    return export_lerobot(cfg, export_dir(cfg))


if __name__ == "__main__":
    from bihil.config import compose_config, to_dict

    print(export_for_config(to_dict(compose_config(sys.argv[1:]))))
