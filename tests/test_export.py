"""LeRobot v3 export, checked against LeRobot's documented layout (LeRobot does not install beside our
CPU torch): meta files, episode offsets into the shared data and video files, torques and subtask labels
carried along, decoded video frames in order; the export flow through Prefect's harness."""

from __future__ import annotations

import json

import imageio_ffmpeg
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from lerobot_doctor import assert_structurally_sound
from synthetic_dataset import ARM_CODE, JOINT_NAMES, frame_brightness, write_synthetic_dataset
from test_annotations import load_flow

from bihil.data.annotations import import_for_config
from bihil.data.layout import DatasetLayout
from bihil.data.lerobot_export import ExportError, check_lerobot_v3, export_dir, export_for_config


@pytest.fixture
def exported(make_cfg):
    cfg = make_cfg()
    layout = DatasetLayout.from_config(cfg)
    syn = write_synthetic_dataset(layout.processed_dir, layout.raw_dir, cfg["task"]["subtasks"], n_episodes=2)
    import_for_config(cfg)
    return cfg, layout, syn, export_for_config(cfg)


def test_export_has_the_v3_layout(exported):
    cfg, layout, syn, root = exported
    assert root == layout.processed_dir / "lerobot" == export_dir(cfg)
    assert check_lerobot_v3(root) == []
    info = json.loads((root / "meta" / "info.json").read_text())
    n = int(syn.duration_s * syn.camera_rate_hz)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 100
    assert info["total_episodes"] == 2 and info["total_frames"] == 2 * n
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    for cam in syn.cameras:
        f = info["features"][f"observation.images.{cam}"]
        assert f["dtype"] == "video" and f["shape"] == [48, 64, 3] and f["info"]["video.codec"] == "h264"
    names = info["features"]["observation.state"]["names"]
    assert names[0] == "follower.joint1.pos" and "follower.gripper.effort" in names
    assert info["features"]["action"]["names"][0] == "leader.joint1.pos"
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert len(stats["observation.state"]["mean"]) == 3 * len(JOINT_NAMES)
    assert np.array(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)


def test_state_action_and_labels_carry_torques_and_subtasks(exported):
    cfg, layout, syn, root = exported
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    state = np.stack(data["observation.state"].to_numpy(zero_copy_only=False))
    action = np.stack(data["action"].to_numpy(zero_copy_only=False))
    frame = data["frame_index"].to_numpy()
    sample = frame * 10  # the joint sample at each 100 Hz frame
    nj = len(JOINT_NAMES)
    np.testing.assert_array_equal(state[:, 0], sample + ARM_CODE["follower"])  # position
    np.testing.assert_array_equal(state[:, nj], 2 * sample + ARM_CODE["follower"])  # velocity
    np.testing.assert_array_equal(state[:, 2 * nj], 3 * sample + ARM_CODE["follower"])  # effort (RFOB torque)
    np.testing.assert_array_equal(action[:, 2 * nj], 3 * sample + ARM_CODE["leader"])
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert tasks.index.name == "task"
    by_index = {int(i): t for t, i in tasks["task_index"].items()}
    instructions = [s["instruction"] for s in cfg["task"]["subtasks"]]
    sub = data["subtask_index"].to_numpy()
    assert [by_index[i] for i in data["task_index"].to_pylist()] == [instructions[i] for i in sub]
    labels = pq.read_table(layout.processed_dir / "annotations.parquet")
    assert set(sub.tolist()) == set(labels["subtask_index"].to_pylist())
    spr = data["spr"].to_numpy()
    assert spr.min() == 0.0 and 0.9 < spr.max() <= 1.0 and data["keyframe"].to_numpy().any()


def test_a_recordings_failed_tries_are_marked_frame_by_frame(make_cfg):
    """`excluded_s` (the spans the DABI copies mark and the low level leaves out) travels as the `excluded` column."""
    from test_dabi import _set_excluded

    cfg = make_cfg()
    layout = DatasetLayout.from_config(cfg)
    syn = write_synthetic_dataset(layout.processed_dir, layout.raw_dir, cfg["task"]["subtasks"], n_episodes=2)
    import_for_config(cfg)
    _set_excluded(layout, {syn.episodes[1]: [[0.5, 0.8]]})
    root = export_for_config(cfg)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["excluded"]["dtype"] == "bool" and check_lerobot_v3(root) == []
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    ep, frame = data["episode_index"].to_numpy(), data["frame_index"].to_numpy()
    want = (ep == 1) & (frame >= 50) & (frame < 80)  # 100 Hz frames: 0.5 s to 0.8 s of the second episode
    np.testing.assert_array_equal(data["excluded"].to_numpy(zero_copy_only=False), want)
    assert_structurally_sound(root)


def test_episodes_index_into_the_shared_data_and_video_files(exported):
    cfg, layout, syn, root = exported
    eps = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    n = int(syn.duration_s * syn.camera_rate_hz)
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, n), (n, 2 * n)]
    assert [e["bihil/episode_id"] for e in eps] == syn.episodes
    assert eps[0]["tasks"][0] == cfg["task"]["subtasks"][0]["instruction"]
    key = f"videos/observation.images.{syn.cameras[0]}"
    assert eps[1][f"{key}/from_timestamp"] == pytest.approx(n / 100) and eps[1][f"{key}/to_timestamp"] == 2 * n / 100
    # decode the shared video: frame from_timestamp * fps + i of episode 1 is its frame i
    reader = imageio_ffmpeg.read_frames(str(root / "videos" / f"observation.images.{syn.cameras[0]}" /
                                            "chunk-000" / "file-000.mp4"))  # fmt: skip
    meta = next(reader)
    assert meta["size"] == (64, 48)
    frames = [np.frombuffer(f, np.uint8).reshape(48, 64, 3) for f in reader]
    assert len(frames) == 2 * n
    start = round(eps[1][f"{key}/from_timestamp"] * 100)
    for i in (0, 1, 57, n - 1):
        assert abs(float(frames[start + i].mean()) - frame_brightness(i)) < 4, i


def test_the_checker_finds_broken_exports(exported):
    *_, root = exported
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["total_frames"] += 1
    info["features"]["a/b"] = {"dtype": "float32", "shape": [1], "names": None}
    info_path.write_text(json.dumps(info))
    problems = check_lerobot_v3(root)
    assert any("totals" in p for p in problems) and any("'/'" in p for p in problems)
    (root / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4").unlink()
    assert any("missing" in p for p in check_lerobot_v3(root))


def test_a_failed_export_leaves_the_previous_one(exported):
    cfg, layout, syn, root = exported
    before = (root / "meta" / "info.json").read_bytes()
    table = pq.read_table(layout.annotations_path)
    pq.write_table(table.filter(table["episode_id"].to_numpy(zero_copy_only=False) != syn.episodes[1]),
                   layout.annotations_path)  # fmt: skip
    with pytest.raises(ExportError, match=f"episode {syn.episodes[1]} has no annotations"):
        export_for_config(cfg)
    assert (root / "meta" / "info.json").read_bytes() == before
    assert not [p for p in root.parent.iterdir() if p.name.startswith(".")]


def test_export_flow(prefect_harness, make_cfg):
    cfg = make_cfg()
    layout = DatasetLayout.from_config(cfg)
    write_synthetic_dataset(layout.processed_dir, layout.raw_dir, cfg["task"]["subtasks"], n_episodes=1)
    import_for_config(cfg)
    out = load_flow("augment").export_lerobot_flow(cfg)
    assert check_lerobot_v3(out) == []


def test_annotate_augment_export_run_on_the_converters_output(make_cfg):
    """The stages after conversion on what `bihil.data.convert` writes from recorder MCAPs."""
    from bihil.data.annotations import write_csv
    from bihil.data.convert import convert_dataset
    from bihil.data.dabi import build_dabi, read_dabi
    from bihil.record.synthetic import synthetic_recording
    from bihil.record.writer import write_episode_mcap

    cfg = make_cfg()
    layout = DatasetLayout.from_config(cfg)
    subtasks = cfg["task"]["subtasks"]
    duration = 1.2
    for i in range(2):
        ep = f"balls_{i:03d}"
        write_episode_mcap(layout.mcap_path(ep), synthetic_recording(ep, duration_s=duration, seed=i))
        bounds = np.linspace(0.0, duration, len(subtasks) + 1)
        write_csv(layout.annotations_csv_path(ep), ep,
                  [(bounds[k], bounds[k + 1], s["instruction"]) for k, s in enumerate(subtasks)])  # fmt: skip
    convert_dataset(cfg)
    import_for_config(cfg)
    build_dabi(cfg)
    table = read_dabi(layout)
    assert len(set(table["copy_id"].to_pylist())) == 20 and table.num_rows == 20 * round(duration * 100)
    root = export_for_config(cfg)
    assert check_lerobot_v3(root) == []
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["names"][0].startswith("follower.")
    # LeRobot's own dataset doctor reads it as a v3 dataset (the bimanual export: tests/test_bimanual_pipeline.py).
    assert_structurally_sound(root)
