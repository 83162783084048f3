"""DABI: the offsets, alignment at the first and last frame, 6 demos -> 60 copies, images referenced not
copied, the split by parent episode (no leakage), and the augment flow through Prefect's harness."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from synthetic_dataset import ARM_CODE, write_synthetic_dataset
from test_annotations import load_flow

from bihil.data.annotations import import_for_config
from bihil.data.dabi import (
    DABI_COLUMNS,
    DabiError,
    build_dabi,
    dabi_offsets,
    dabi_path,
    read_dabi,
    read_meta,
)
from bihil.data.labels import frame_times, read_segments, step_labels, write_labels
from bihil.data.layout import DatasetLayout
from bihil.data.splits import read_splits, split_episode_ids, split_episodes, write_splits


@pytest.fixture
def built(make_cfg):
    """6 synthetic demos of 3 s (3 left, 3 right), annotated; DABI not yet run."""
    cfg = make_cfg()
    layout = DatasetLayout.from_config(cfg)
    syn = write_synthetic_dataset(layout.processed_dir, layout.raw_dir, cfg["task"]["subtasks"], n_episodes=6)
    import_for_config(cfg)
    return cfg, layout, syn


def test_offsets_are_the_n_samples_around_the_image():
    assert dabi_offsets(1000, 100, 10).tolist() == [-5, -4, -3, -2, -1, 0, 1, 2, 3, 4]
    odd = dabi_offsets(1000, 100, 5)
    assert odd.tolist() == [-4, -2, 0, 2, 4] and odd.sum() == 0  # odd N: exactly symmetric
    assert dabi_offsets(1000, 50, 10).tolist() == list(range(-10, 10, 2))
    with pytest.raises(DabiError, match="must divide"):
        dabi_offsets(1000, 100, 3)
    with pytest.raises(DabiError, match="whole multiple"):
        dabi_offsets(1000, 30, 10)


def test_six_demos_give_sixty_aligned_copies(built):
    cfg, layout, syn = built
    build_dabi(cfg)
    table = read_dabi(layout)
    n_frames = int(syn.duration_s * syn.camera_rate_hz)
    assert tuple(table.column_names[: len(DABI_COLUMNS)]) == DABI_COLUMNS
    copies = table["copy_id"].to_pylist()
    assert len(set(copies)) == 60 and table.num_rows == 60 * n_frames
    meta = read_meta(layout)
    assert sum(len(e["copies"]) for e in meta["episodes"].values()) == 60
    assert meta["offsets_samples"] == list(range(-5, 5)) and meta["cameras"] == syn.cameras
    for cid in set(copies):
        rows = table.filter(pc.field("copy_id") == cid)
        assert rows["step"].to_pylist() == list(range(n_frames))  # a full 100 Hz copy
        assert len(set(rows["offset_index"].to_pylist())) == 1 and len(set(rows["parent_episode"].to_pylist())) == 1
    # images are referenced, not copied
    assert not any(pa.types.is_binary(f.type) for f in table.schema)


def test_each_row_pairs_its_frame_with_the_offset_joint_sample(built):
    cfg, layout, syn = built
    build_dabi(cfg)
    ep = syn.episodes[0]
    t = pq.read_table(dabi_path(layout, ep))
    step, k = t["step"].to_numpy(), t["offset_index"].to_numpy()
    jidx = t["joint_index"].to_numpy()
    offsets = np.array(range(-5, 5))
    frame_sample = step * 10  # frame i at 10 i ms, joint sample j at j ms
    expected = np.clip(frame_sample + offsets[k], 0, int(syn.duration_s * syn.joint_rate_hz) - 1)
    np.testing.assert_array_equal(jidx, expected)
    np.testing.assert_array_equal(t["joint_t_ns"].to_numpy(), expected * 1_000_000)
    # the values come from that sample: follower state is the input, leader state the target
    fpos = np.stack(t["follower_position"].to_numpy(zero_copy_only=False))
    lpos = np.stack(t["leader_position"].to_numpy(zero_copy_only=False))
    lvel = np.stack(t["leader_velocity"].to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(fpos[:, 0], expected + ARM_CODE["follower"])
    np.testing.assert_array_equal(lpos[:, 0], expected + ARM_CODE["leader"])
    np.testing.assert_array_equal(lvel[:, 0], 2 * expected + ARM_CODE["leader"])
    # interior frames: the 10 copies use 10 distinct samples, and together every sample exactly once
    interior = (step > 0) & (step < step.max())
    counts = np.bincount(jidx[interior], minlength=int(syn.duration_s * syn.joint_rate_hz))
    assert set(counts[5:-15].tolist()) == {1}


def test_alignment_at_the_first_and_last_frame(built):
    cfg, layout, syn = built
    ep = syn.episodes[1]
    # cut the joint stream 3 samples after the last frame (2.990 s): offsets +3, +4 fall past its end
    jpath = layout.joints_path(ep)
    pq.write_table(pq.read_table(jpath).slice(0, 2993), jpath)
    build_dabi(cfg)
    t = pq.read_table(dabi_path(layout, ep))
    first = t.filter(pc.field("step") == 0).sort_by("offset_index")
    assert first["offset_samples"].to_pylist() == list(range(-5, 5))
    assert first["joint_index"].to_pylist() == [0, 0, 0, 0, 0, 0, 1, 2, 3, 4]  # clamped before t = 0
    assert first["t"].to_pylist() == [0.0] * 10 and first["frame_index"].to_pylist() == [0] * 10
    last = t.filter(pc.field("step") == 299).sort_by("offset_index")
    assert last["joint_index"].to_pylist() == [2985, 2986, 2987, 2988, 2989, 2990, 2991, 2992, 2992, 2992]
    assert last["frame_t_ns"].to_pylist() == [2_990_000_000] * 10
    fpos = np.stack(last["follower_position"].to_numpy(zero_copy_only=False))[:, 0]
    np.testing.assert_array_equal(fpos, last["joint_index"].to_numpy())


def test_labels_are_those_of_the_image_time_in_every_copy(built):
    cfg, layout, syn = built
    build_dabi(cfg)
    ep = syn.episodes[2]
    _, ft = frame_times(layout.frames_path(ep), syn.cameras[0])
    want = step_labels(ft, read_segments(layout.annotations_path)[ep], cfg["data"]["labels"])
    t = pq.read_table(dabi_path(layout, ep))
    for k in (0, 9):
        c = t.filter(pc.field("offset_index") == k)
        np.testing.assert_array_equal(c["spr"].to_numpy(), want["spr"])
        np.testing.assert_array_equal(c["subtask_index"].to_numpy(), want["subtask_index"])
        np.testing.assert_array_equal(c["keyframe"].to_numpy(), want["keyframe"])
        assert c["instruction"].to_pylist() == want["instruction"].tolist()


def _set_excluded(layout, spans_by_episode):
    """The episode table with an `excluded_s` column as the converter writes it (nested lists: JSON)."""
    table = pq.read_table(layout.episodes_path)
    table = table.drop_columns([c for c in table.column_names if c == "excluded_s"])
    col = [json.dumps(spans_by_episode[e]) if e in spans_by_episode else None for e in table["episode_id"].to_pylist()]
    pq.write_table(table.append_column("excluded_s", pa.array(col, pa.string())), layout.episodes_path)


def test_excluded_spans_mark_their_steps_in_every_copy(built):
    """A recording's `excluded_s` (the operator's fumbled tries) marks the steps in [start, end) of every copy;
    other episodes, and a table rebuilt after the spans changed, follow the episode table."""
    cfg, layout, syn = built
    ep, other = syn.episodes[1], syn.episodes[4]
    _set_excluded(layout, {ep: [[0.5, 0.8], [2.0, 2.105]]})
    build_dabi(cfg)
    t = pq.read_table(dabi_path(layout, ep))
    step, excluded = t["step"].to_numpy(), t["excluded"].to_numpy(zero_copy_only=False)
    want = ((step >= 50) & (step < 80)) | ((step >= 200) & (step < 211))  # frame i at 10 i ms
    np.testing.assert_array_equal(excluded, want)
    assert excluded.sum() == 10 * (30 + 11)
    assert not pc.any(pq.read_table(dabi_path(layout, other))["excluded"]).as_py()
    _set_excluded(layout, {ep: [[0.5, 0.8], [2.0, 9.0]]})  # past the episode's 3 s
    with pytest.raises(DabiError, match=rf"{layout.episodes_path} \(episode {ep}\): excluded_s\[1\] = \[2\.0, 9\.0\]"):
        build_dabi(cfg)


def test_a_failed_try_restarts_the_spr_in_the_copies_and_the_label_table(built):
    """With `spr_restart_at_retry` the DABI copies and `labels.parquet` both take the retry's clock from the
    end of the failed try (`excluded_s`), the same labels as `step_labels` with the spans."""
    cfg, layout, syn = built
    ep = syn.episodes[1]
    seg = read_segments(layout.annotations_path)[ep]
    a, b = seg.start_s[0], (seg.start_s[0] + seg.end_s[0]) / 2  # a try over the first half of the first subtask
    _set_excluded(layout, {ep: [[float(a), float(b)]]})
    cfg = {**cfg, "data": {**cfg["data"], "labels": {**cfg["data"]["labels"], "spr_restart_at_retry": True}}}
    build_dabi(cfg)
    write_labels(cfg)
    _, ft = frame_times(layout.frames_path(ep), syn.cameras[0])
    want = step_labels(ft, seg, cfg["data"]["labels"], [[a, b]])
    retry = int(np.searchsorted(ft, b))
    assert want["spr"][retry] < 0.05 and want["spr"][retry - 1] > 0.95  # the try's clock ran out, the retry's starts
    copy0 = pq.read_table(dabi_path(layout, ep)).filter(pc.field("offset_index") == 0)
    np.testing.assert_array_equal(copy0["spr"].to_numpy(), want["spr"])
    table = pq.read_table(layout.processed_dir / "labels.parquet").filter(pc.field("episode_id") == ep)
    np.testing.assert_array_equal(table.sort_by("step")["spr"].to_numpy(), want["spr"])


def test_augmented_table_is_not_ten_times_the_source(built):
    cfg, layout, _ = built
    build_dabi(cfg)

    def size(paths):
        return sum(p.stat().st_size for p in paths)

    joints = size(layout.joints_dir.glob("*.parquet"))
    source = joints + size(layout.frames_dir.glob("*.parquet"))
    dabi = size(layout.dabi_dir.glob("*.parquet"))
    # the copies re-lay the 1 kHz stream once (each sample in one copy) plus labels; images stay put
    assert dabi < 3 * joints, (dabi, joints)
    assert dabi / source < 2.0, (dabi, source)


def test_split_is_by_parent_episode_without_leakage(built):
    cfg, layout, syn = built
    build_dabi(cfg)
    write_splits(cfg)
    doc = read_splits(layout)
    train, val = set(doc["episodes"]["train"]), set(doc["episodes"]["val"])
    assert train and val and not train & val and train | val == set(syn.episodes)
    assert doc["failed"] == []
    tr, va = read_dabi(layout, split_episode_ids(layout, "train")), read_dabi(layout, split_episode_ids(layout, "val"))
    assert set(tr["parent_episode"].to_pylist()) == train and set(va["parent_episode"].to_pylist()) == val
    assert not set(tr["copy_id"].to_pylist()) & set(va["copy_id"].to_pylist())
    assert len(set(va["copy_id"].to_pylist())) == 10 * len(val) and set(doc["copies"]["val"]) == set(
        va["copy_id"].to_pylist()
    )


def test_split_is_balanced_seeded_and_overridable():
    eps = {f"e{i}": {"configuration": "left" if i % 2 == 0 else "right"} for i in range(6)}
    cfg = {"val_fraction": 0.34, "min_val_episodes": 1, "balance_by": "configuration", "val_episodes": []}
    a = split_episodes(eps, cfg, seed=3)
    assert a == split_episodes(eps, cfg, seed=3)
    assert sorted(eps[e]["configuration"] for e in a["val"]) == ["left", "right"]
    draws = {tuple(split_episodes(eps, cfg, seed=s)["val"]) for s in range(20)}
    assert len(draws) > 1  # the seed matters
    assert split_episodes(eps, {**cfg, "val_fraction": 0.0}, 0)["val"] != []  # min_val_episodes
    assert split_episodes({"only": {"configuration": "x"}}, cfg, 0) == {"train": ["only"], "val": []}
    assert split_episodes(eps, {**cfg, "val_episodes": ["e5"]}, 0)["val"] == ["e5"]
    with pytest.raises(ValueError, match="unknown episode"):
        split_episodes(eps, {**cfg, "val_episodes": ["e9"]}, 0)


def test_failed_demonstrations_are_in_neither_split():
    eps = {f"e{i}": {"configuration": "left" if i % 2 == 0 else "right", "success": i != 3} for i in range(6)}
    cfg = {"val_fraction": 0.34, "min_val_episodes": 1, "balance_by": "configuration", "val_episodes": []}
    for seed in range(10):
        split = split_episodes(eps, {**cfg, "exclude_failed": True}, seed)
        assert "e3" not in split["train"] + split["val"]
        assert sorted(split["train"] + split["val"]) == ["e0", "e1", "e2", "e4", "e5"]
    kept = split_episodes(eps, {**cfg, "exclude_failed": False}, 0)
    assert "e3" in kept["train"] + kept["val"]
    with pytest.raises(ValueError, match="unknown episode.*marked unsuccessful"):
        split_episodes(eps, {**cfg, "val_episodes": ["e3"]}, 0)
    with pytest.raises(ValueError, match="every episode .* is marked unsuccessful"):
        split_episodes({"a": {"configuration": "x", "success": False}}, cfg, 0)


def test_rerun_keeps_unchanged_episodes_and_redoes_changed_ones(built):
    cfg, layout, syn = built
    build_dabi(cfg)
    mtimes = {ep: dabi_path(layout, ep).stat().st_mtime_ns for ep in syn.episodes}
    build_dabi(cfg)
    assert {ep: dabi_path(layout, ep).stat().st_mtime_ns for ep in syn.episodes} == mtimes
    csv = layout.raw_dir / f"{syn.episodes[0]}.annotations.csv"
    lines = csv.read_text().splitlines()
    b = syn.boundaries[syn.episodes[0]]
    moved = f"{b[1] + 0.05:.3f}"
    lines[1] = lines[1].replace(f",{b[1]:.3f},", f",{moved},")
    lines[2] = lines[2].replace(f"{syn.episodes[0]},{b[1]:.3f},", f"{syn.episodes[0]},{moved},")
    csv.write_text("\n".join(lines) + "\n")
    import_for_config(cfg)
    build_dabi(cfg)
    after = {ep: dabi_path(layout, ep).stat().st_mtime_ns for ep in syn.episodes}
    assert after[syn.episodes[0]] != mtimes[syn.episodes[0]]
    assert all(after[e] == mtimes[e] for e in syn.episodes[1:])


def test_misaligned_inputs_are_reported_by_file(built):
    cfg, layout, syn = built
    ep = syn.episodes[3]
    jpath = layout.joints_path(ep)
    pq.write_table(pq.read_table(jpath).slice(0, 2000), jpath)  # joints end at 2 s, frames run to 3 s
    with pytest.raises(DabiError, match=rf"{jpath}: frame at 2\.\d+ s has no joint sample"):
        build_dabi(cfg)
    assert not list(layout.dabi_dir.glob(".*tmp"))


def test_episode_without_annotations_is_refused(built):
    cfg, layout, syn = built
    table = pq.read_table(layout.annotations_path)
    pq.write_table(table.filter(pc.field("episode_id") != syn.episodes[5]), layout.annotations_path)
    with pytest.raises(DabiError, match=f"{layout.annotations_path}: episode {syn.episodes[5]} has no annotations"):
        build_dabi(cfg)


def test_camera_drift_is_reported(built):
    cfg, layout, syn = built
    ep = syn.episodes[4]
    fpath = layout.frames_path(ep)
    frames = pq.read_table(fpath)
    is_second = pc.equal(frames["camera"], syn.cameras[1])
    shifted = pc.if_else(is_second, pc.add(frames["t_ns"], 3_000_000), frames["t_ns"])
    pq.write_table(frames.set_column(frames.schema.get_field_index("t_ns"), "t_ns", shifted), fpath)
    with pytest.raises(DabiError, match=rf"{fpath}: camera '{syn.cameras[1]}' frame \d+ is 3.000 ms off"):
        build_dabi(cfg)


def test_augment_flow_writes_dabi_and_splits(prefect_harness, built):
    cfg, layout, syn = built
    flows = load_flow("augment")
    out = flows.augment_flow(cfg)
    assert json.loads((layout.dabi_dir / "splits.json").read_text())["by"] == "parent_episode"
    assert out["dabi"] == str(layout.dabi_dir)
    assert len(read_meta(layout)["episodes"]) == len(syn.episodes)
