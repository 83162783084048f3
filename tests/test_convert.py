"""MCAP -> Parquet conversion: the tables, re-runs that convert only what changed, bad recordings reported
by name while the good ones convert, nothing partial left behind, and the flow through Prefect."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

import bihil.data.convert as convert_mod
from bihil.data.convert import convert_dataset, file_sha256, read_frame
from bihil.data.episodes import read_episodes
from bihil.data.layout import DatasetLayout
from bihil.record.synthetic import synthetic_recording
from bihil.record.writer import EpisodeRecording, write_episode_mcap

DURATION = 0.3  # s: 300 joint samples and 30 frames per camera


def _write(layout: DatasetLayout, index: int, rec: EpisodeRecording | None = None, **kw) -> Path:
    ep = f"balls_{index:03d}"
    rec = rec or synthetic_recording(ep, duration_s=DURATION, seed=index, **kw)
    path = layout.mcap_path(ep)
    write_episode_mcap(path, rec, chunk_size=16 << 10)
    return path


@pytest.fixture
def cfg(make_cfg) -> dict:
    return make_cfg("task=balls", "convert.frame_row_group_size=8")


@pytest.fixture
def layout(cfg) -> DatasetLayout:
    return DatasetLayout.from_config(cfg)


def _all_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_tables_follow_the_contract(cfg, layout):
    recs = {}
    for i in range(2):
        recs[f"balls_{i:03d}"] = synthetic_recording(f"balls_{i:03d}", duration_s=DURATION, seed=i)
        _write(layout, i, recs[f"balls_{i:03d}"])
    report = convert_dataset(cfg)
    assert report.converted == ["balls_000", "balls_001"] and not report.failed
    assert report.frames == 2 * 2 * 30

    episodes = read_episodes(layout.episodes_path)  # the later stages' reader takes it
    assert list(episodes) == ["balls_000", "balls_001"]
    row = episodes["balls_001"]
    assert row["source_file"] == "balls_001.mcap"
    assert row["source_sha256"] == file_sha256(layout.mcap_path("balls_001"))
    assert row["schema_version"] == convert_mod.SCHEMA_VERSION
    assert row["cameras"] == ["top", "gripper"] and row["configuration"] == "right"
    assert row["joint_names"] == recs["balls_001"].joint_names
    assert row["n_joint_samples"] == 300 and row["joint_rate_hz"] == 1000.0

    rec = recs["balls_001"]
    joints = pq.read_table(layout.joints_path("balls_001"))
    assert joints.column_names == ["t_ns", "t"] + [
        f"{arm}_{q}" for arm in ("leader", "follower") for q in ("position", "velocity", "effort")
    ]
    assert joints.schema.field("leader_effort").type == pa.list_(pa.float32(), 5)
    assert np.array_equal(joints["t_ns"].to_numpy(), rec.joint_t_ns)
    assert np.allclose(joints["t"].to_numpy(), rec.joint_t_ns / 1e9, rtol=0, atol=1e-12)
    for arm in ("leader", "follower"):
        for q in ("position", "velocity", "effort"):
            got = np.stack(joints[f"{arm}_{q}"].to_numpy(zero_copy_only=False))
            assert np.array_equal(got, rec.joints[arm][q].astype(np.float32)), (arm, q)

    pf = pq.ParquetFile(layout.frames_path("balls_001"))
    assert pf.schema_arrow.names == ["camera", "frame_index", "t_ns", "t", "jpeg"]
    assert pf.schema_arrow.field("frame_index").type == pa.int32()
    assert pf.metadata.num_rows == 60 and pf.metadata.num_row_groups == math.ceil(60 / 8)  # small row groups
    frames = pf.read()
    for cam in ("top", "gripper"):
        sub = frames.filter(pc.equal(frames["camera"], cam))
        assert sub["frame_index"].to_pylist() == list(range(30))
        assert np.array_equal(sub["t_ns"].to_numpy(), rec.camera_t_ns[cam])
        assert sub["jpeg"].to_pylist() == rec.camera_jpeg[cam]
    assert frames["t_ns"].to_pylist() == sorted(frames["t_ns"].to_pylist())  # a step's cameras side by side
    assert read_frame(layout.frames_path("balls_001"), "gripper", 17) == rec.camera_jpeg["gripper"][17]


def test_rerun_converts_only_what_changed(cfg, layout, make_cfg, monkeypatch):
    for i in range(3):
        _write(layout, i)
    assert convert_dataset(cfg).converted == ["balls_000", "balls_001", "balls_002"]
    stamp = {p: p.stat().st_mtime_ns for p in layout.processed_dir.rglob("*.parquet")}

    again = convert_dataset(cfg)
    assert again.converted == [] and again.unchanged == ["balls_000", "balls_001", "balls_002"]
    assert all(p.stat().st_mtime_ns == t for p, t in stamp.items() if p != layout.episodes_path)

    _write(layout, 1, synthetic_recording("balls_001", duration_s=DURATION, seed=42))  # re-recorded
    changed = convert_dataset(cfg)
    assert changed.converted == ["balls_001"] and sorted(changed.unchanged) == ["balls_000", "balls_002"]
    assert read_episodes(layout.episodes_path)["balls_001"]["seed"] == 42
    assert layout.joints_path("balls_000").stat().st_mtime_ns == stamp[layout.joints_path("balls_000")]

    monkeypatch.setattr(convert_mod, "SCHEMA_VERSION", convert_mod.SCHEMA_VERSION + 1)
    assert len(convert_dataset(cfg).converted) == 3  # a new schema version reconverts everything
    monkeypatch.undo()
    assert len(convert_dataset(make_cfg("task=balls", "convert.force=true")).converted) == 3

    layout.mcap_path("balls_002").unlink()  # a recording removed: its episode leaves the dataset
    pruned = convert_dataset(cfg)
    assert pruned.pruned == ["balls_002"] and list(read_episodes(layout.episodes_path)) == [
        "balls_000",
        "balls_001",
    ]
    assert not layout.joints_path("balls_002").exists() and not layout.frames_path("balls_002").exists()


def _bad_recordings(layout: DatasetLayout) -> dict[str, str]:
    """Write one bad file per kind of fault; returns file name -> the expected message (a regex)."""
    good = _write(layout, 0).read_bytes()
    expected = {}

    with open(_write(layout, 1), "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[2]
    data = layout.mcap_path("balls_001").read_bytes()
    layout.mcap_path("balls_001").write_bytes(data[: chunk.chunk_start_offset + chunk.chunk_length // 2])
    expected["balls_001.mcap"] = "truncated: the file ends inside a chunk record"

    corrupt = bytearray(good)
    corrupt[len(good) // 2] ^= 0x5A
    layout.mcap_path("balls_002").write_bytes(bytes(corrupt.replace(b'"balls_000"', b'"balls_002"')))
    expected["balls_002.mcap"] = r"corrupt chunk at byte \d+"

    rec = synthetic_recording("balls_003", duration_s=DURATION, seed=3)
    del rec.camera_t_ns["top"], rec.camera_jpeg["top"]
    _write(layout, 3, rec)
    expected["balls_003.mcap"] = "missing channel /camera/top/compressed"

    rec = synthetic_recording("balls_004", duration_s=DURATION, seed=4)
    rec.metadata["camera_rate_hz"] = 30.0
    _write(layout, 4, rec)
    expected["balls_004.mcap"] = "camera top: measured rate 100 Hz disagrees with the metadata's 30 Hz"

    rec = synthetic_recording("balls_005", duration_s=DURATION, seed=5)
    keep = np.r_[0:100, 110:300]  # ten samples dropped; the metadata's count agrees, the gap does not
    rec.joint_t_ns = rec.joint_t_ns[keep]
    for arrays in rec.joints.values():
        for q in arrays:
            arrays[q] = arrays[q][keep]
    rec.metadata["n_joint_samples"] = len(keep)
    _write(layout, 5, rec)
    expected["balls_005.mcap"] = r"joint states: a gap of 11.000 ms after t = 0.099000 s"

    rec = synthetic_recording("balls_006", duration_s=DURATION, seed=6)
    rec.metadata["n_joint_samples"] = 400
    _write(layout, 6, rec)
    expected["balls_006.mcap"] = "joint states: 300 samples, the metadata says 400"

    rec = synthetic_recording("balls_007", duration_s=DURATION, seed=7)
    rec.joints["follower"]["effort"][123, 2] = np.nan
    _write(layout, 7, rec)
    expected["balls_007.mcap"] = r"follower effort of joint 'elbow' is nan at sample 123"

    _write(layout, 8, synthetic_recording("balls_008", duration_s=DURATION, seed=8, task="cups"))
    expected["balls_008.mcap"] = "recording of task 'cups' in the folder of task 'balls'"

    _write(layout, 9)  # good
    return expected


def test_bad_recordings_are_reported_by_name_and_the_good_ones_convert(cfg, layout):
    expected = _bad_recordings(layout)
    report = convert_dataset(cfg)
    assert report.converted == ["balls_000", "balls_009"]
    assert sorted(report.failed) == sorted(expected)
    for name, pattern in expected.items():
        assert str(layout.mcap_path(name.removesuffix(".mcap"))) in report.failed[name]
        assert re.search(pattern, report.failed[name]), (name, report.failed[name])
    assert list(read_episodes(layout.episodes_path)) == ["balls_000", "balls_009"]
    assert _all_files(layout.processed_dir) == [
        "convert_failures.json",
        "episodes.parquet",
        "frames/balls_000.parquet",
        "frames/balls_009.parquet",
        "joints/balls_000.parquet",
        "joints/balls_009.parquet",
    ]  # nothing of the bad files, no temporaries
    # the failures are kept beside the table, for the stages after it (the annotate stage names them)
    assert convert_mod.read_failures(layout) == report.failed
    _write(layout, 1)  # re-recorded: the next run converts it and forgets its failure
    assert "balls_001.mcap" not in convert_mod.read_failures(layout) or convert_dataset(cfg).converted == ["balls_001"]
    assert "balls_001.mcap" not in convert_mod.read_failures(layout)


def test_a_recording_gone_bad_keeps_its_earlier_conversion(cfg, layout):
    path = _write(layout, 0)
    _write(layout, 1)
    convert_dataset(cfg)
    before = {p: p.read_bytes() for p in layout.processed_dir.rglob("*.parquet")}
    path.write_bytes(path.read_bytes()[:-100])  # cut mid-summary
    report = convert_dataset(cfg)
    assert list(report.failed) == ["balls_000.mcap"] and "truncated" in report.failed["balls_000.mcap"]
    assert report.unchanged == ["balls_001"]
    assert {p: p.read_bytes() for p in layout.processed_dir.rglob("*.parquet")} == before


def test_an_interrupted_conversion_leaves_nothing_partial(cfg, layout, monkeypatch):
    _write(layout, 0)
    real = pq.write_table
    calls = []

    def dying_write(table, where, **kw):
        calls.append(where)
        if len(calls) == 2:  # the joints are written, the frames are not
            raise KeyboardInterrupt
        return real(table, where, **kw)

    monkeypatch.setattr(convert_mod.pq, "write_table", dying_write)
    with pytest.raises(KeyboardInterrupt):
        convert_dataset(cfg)
    assert len(calls) == 2
    assert _all_files(layout.processed_dir) == []  # not even the joint table that was complete

    monkeypatch.undo()
    convert_dataset(cfg)
    _write(layout, 1)
    monkeypatch.setattr(convert_mod.pq, "write_table", dying_write)
    calls.clear()
    table_before = layout.episodes_path.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        convert_dataset(cfg)
    assert layout.episodes_path.read_bytes() == table_before
    assert not layout.joints_path("balls_001").exists()


def test_convert_flow_through_prefect(prefect_harness, make_cfg):
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "flows"))
    from convert import run  # flows/ is not a package: the flow runs as a script

    cfg = make_cfg("task=balls", "runner.kind=thread", "runner.max_workers=2")
    layout = DatasetLayout.from_config(cfg)
    for i in range(3):
        _write(layout, i)
    layout.mcap_path("balls_002").write_bytes(layout.mcap_path("balls_002").read_bytes()[:5000])
    report = run(cfg)
    assert report["converted"] == ["balls_000", "balls_001"]
    assert list(report["failed"]) == ["balls_002.mcap"] and "truncated" in report["failed"]["balls_002.mcap"]
    assert list(read_episodes(layout.episodes_path)) == ["balls_000", "balls_001"]
    assert run(cfg)["unchanged"] == ["balls_000", "balls_001"]


def _dataset_files(layout: DatasetLayout) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(layout.processed_dir.rglob("*")) if p.is_file()}


def test_a_missing_or_empty_raw_folder_or_a_full_prune_is_refused(cfg, layout, make_cfg, tmp_path):
    from bihil.data.convert import ConvertError

    for i in range(2):
        _write(layout, i)
    convert_dataset(cfg)
    before = _dataset_files(layout)
    typo = make_cfg("task=balls", f"paths.raw_dir={tmp_path / 'rawz'}")
    with pytest.raises(ConvertError, match=r"rawz/balls: the raw folder does not exist; nothing was converted"):
        convert_dataset(typo)
    (tmp_path / "rawz" / "balls").mkdir(parents=True)
    with pytest.raises(ConvertError, match=r"rawz/balls: no recordings \(\*\.mcap\)"):
        convert_dataset(typo)
    other = DatasetLayout.from_config(typo)
    write_episode_mcap(other.mcap_path("balls_007"), synthetic_recording("balls_007", duration_s=DURATION, seed=7))
    with pytest.raises(ConvertError, match="none of the 2 converted episodes .* would prune them all"):
        convert_dataset(typo)
    assert _dataset_files(layout) == before  # nothing converted, pruned or rewritten
    # asked for: the dataset is emptied on purpose
    for p in layout.mcap_files():
        p.unlink()
    report = convert_dataset(make_cfg("task=balls", "convert.allow_prune_all=true"))
    assert report.pruned == ["balls_000", "balls_001"] and pq.read_table(layout.episodes_path).num_rows == 0
    assert not list(layout.joints_dir.glob("*.parquet")) and not list(layout.frames_dir.glob("*.parquet"))
    # pruning some of the episodes (a recording deleted on purpose) needs no switch
    for i in range(3):
        _write(layout, i)
    convert_dataset(cfg)
    layout.mcap_path("balls_001").unlink()
    assert convert_dataset(cfg).pruned == ["balls_001"]


def test_a_stopped_conversion_is_taken_over_by_the_next_run(cfg, layout):
    """A run stopped after some episodes were converted but before it wrote the episode table: the next
    run takes those episodes over as they are (same source hash) and converts only the rest."""
    from bihil.config.convert import ConvertConfig
    from bihil.data.convert import plan_conversion, try_convert_episode

    for i in range(3):
        _write(layout, i)
    ccfg = ConvertConfig(**cfg["convert"])
    for i in range(2):  # what the stopped run got done
        assert try_convert_episode(layout.mcap_path(f"balls_{i:03d}"), layout, ccfg).ok
    stamp = {p: p.stat().st_mtime_ns for p in layout.processed_dir.rglob("*.parquet")}
    plan = plan_conversion(layout, ccfg)
    assert sorted(plan.recovered) == ["balls_000", "balls_001"] and plan.todo == [str(layout.mcap_path("balls_002"))]
    report = convert_dataset(cfg)
    assert report.recovered == ["balls_000", "balls_001"] and report.converted == ["balls_002"]
    assert all(p.stat().st_mtime_ns == t for p, t in stamp.items())  # taken over, not written again
    episodes = read_episodes(layout.episodes_path)
    assert list(episodes) == ["balls_000", "balls_001", "balls_002"]
    assert episodes["balls_000"]["source_sha256"] == file_sha256(layout.mcap_path("balls_000"))
    # a recording changed since: its earlier files are not taken over
    _write(layout, 3)
    assert try_convert_episode(layout.mcap_path("balls_003"), layout, ccfg).ok
    _write(layout, 3, synthetic_recording("balls_003", duration_s=DURATION, seed=99))
    assert convert_dataset(cfg).converted == ["balls_003"]


def test_stale_temporaries_of_killed_writes_are_removed(cfg, layout):
    import subprocess
    import sys

    from bihil.atomic import remove_stale_temporaries, temp_path_for

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # its pid is gone: a temporary named after it is provably stale
    _write(layout, 0)
    layout.joints_dir.mkdir(parents=True)
    stale = layout.joints_dir / f".balls_000.parquet.{dead.pid}.tmp"
    stale_old_form = layout.frames_dir / f".balls_000.parquet.{dead.pid}.tmp"
    stale_old_form.parent.mkdir(parents=True)
    live = temp_path_for(layout.joints_dir / "balls_009.parquet")  # this process's: being written
    other_host = layout.joints_dir / f".balls_000.parquet.{dead.pid}.another-host.tmp"
    for p in (stale, stale_old_form, live, other_host):
        p.write_bytes(b"half-written")
    convert_dataset(cfg)
    assert not stale.exists() and not stale_old_form.exists()
    assert live.exists() and other_host.exists()  # not provably stale: left alone
    assert remove_stale_temporaries(layout.joints_dir) == []
