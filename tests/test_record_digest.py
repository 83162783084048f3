"""balls records the same bytes as before the simulator was rebuilt around arm pairs (MJCF files attached with
MjSpec, one controller and one scripted hand per pair, per-pair topics).

The digests were taken on 2026-12-16 from the code of commit dadb935 (before the refactor), on this project's
2-core CPU machine with MUJOCO_GL=egl (Mesa's software renderer): `record_episode(cfg, 0)` of the `test`
profile. The recording key in the metadata hashes the simulator's source files and so changes with any edit
to them; it is blanked before hashing, everything else is the file's bytes. Three digests, so that a failure
says what moved: the whole file, the joint states (physics and control) and the camera frames (these also
depend on the renderer: on a GPU's EGL they may differ while the joints agree).

The strict subtask checks (2026-12-16: "held" = both finger pads touching the ball, success re-checks the
final state) changed only the file's metadata, so only the file digest was retaken: `subtask_completed_at_s`
of place_green_ball 11.28 -> 11.27 s and of place_white_ball 43.42 -> 43.41 s (the ball leaves the pads one
camera frame before the old test let go of it: 30 mm from the TCP or below 35 mm), and `scene` lost
`held_dist` and gained `ball_friction` (its value unchanged). The joints, frames and annotations are the
same bytes (the checks do not steer the scripted hand while `sim.operator.retries` is 0), the episode still
12/12 with its final state right.

On 2026-12-24 the machine was an AMD EPYC with AVX-512, where MuJoCo's arithmetic rounds differently: the joint
states (and so the file) have other bytes there, the frames and annotations the same. The commit before the
refactor (dadb935, run from a worktree with this venv) records the same joint digest there as today's code, so
each CPU has its own pair of file and joint digests, and a recording must match one CPU's set in full.

On 2026-12-18 the balls scene took a real drawer's slide friction (1 N) and a real ball's rolling friction
(1e-4 m) as its defaults. The digests keep pinning the refactor: the test records with the frictions they were
taken with (`OLD_FRICTION`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from bihil.record.reader import read_episode_mcap, read_metadata
from bihil.record.recorder import ANNOTATION_SUFFIX, record_episode

# the frictions the digests were taken with (the defaults until 2026-12-18)
OLD_FRICTION = ["+task.scene.drawer_friction=0.05", "+task.scene.ball_friction=[1.0,0.01,0.001]"]

# profile=test, episode 0 (balls_000, configuration left, 49.6 s, 12/12 subtasks, 18,236,279 bytes)
_SAME_ON_EVERY_CPU = {
    "frames": "db121014b148eeec8a7d36c38a44cf4c6b736ca1ba938d26fcc36cacff03a29a",
    "annotations": "2f989bc259ced10645762a25df5d2c67bda809d12ff694719a79e458a978582e",
}
BALLS_TEST_EPISODE_BY_CPU = {
    "2-core machine of 2026-12-16": {
        "file": "f852f6ab56ab65c55fdbeb86a08f2dd62af860eca893107c273eff495d6ab7b5",
        "joints": "9424f090cc0671356b863f4e9e0b483a8125867f4b12d27e28660033ae8bd1b5",
        **_SAME_ON_EVERY_CPU,
    },
    "AMD EPYC, AVX-512 (2026-12-24)": {
        "file": "dd96b62720d4ac22e9eb7d469ac0a12fecddf8ec8ca88020c0ad43c61240440f",
        "joints": "e658be86e56c712f93f3af2b14596b7951701c5b6869632494fa5cd313e8c03f",
        **_SAME_ON_EVERY_CPU,
    },
}


def recording_digests(path: Path) -> dict[str, str]:
    """sha256 of the whole file with its recording key blanked, of every arm's joint states (names, times and
    values), of every camera's frames, and of the annotation file beside it."""
    data = path.read_bytes()
    key = json.dumps(read_metadata(path)["recording_key"]).encode()
    if data.count(key) != 1:
        raise AssertionError(f"{path}: the recording key occurs {data.count(key)} times, expected once")
    blank = b'"' + b"0" * (len(key) - 2) + b'"'
    rec = read_episode_mcap(path, data=data)
    joints, frames = hashlib.sha256(), hashlib.sha256()
    joints.update(rec.joint_t_ns.tobytes())
    for arm, arrays in rec.joints.items():
        joints.update(arm.encode() + b"\0" + "\0".join(rec.joint_names[arm]).encode())
        for q in sorted(arrays):
            joints.update(arrays[q].tobytes())
    for cam, jpegs in rec.camera_jpeg.items():
        frames.update(cam.encode() + rec.camera_t_ns[cam].tobytes())
        for jpeg in jpegs:
            frames.update(jpeg)
    return {
        "file": hashlib.sha256(data.replace(key, blank)).hexdigest(),
        "joints": joints.hexdigest(),
        "frames": frames.hexdigest(),
        "annotations": hashlib.sha256(path.with_name(path.stem + ANNOTATION_SUFFIX).read_bytes()).hexdigest(),
    }


@pytest.mark.slow
def test_balls_records_the_same_bytes_as_before_the_arm_pair_refactor(tmp_path):
    from bihil.config import compose_config, to_dict

    cfg = to_dict(compose_config(["profile=test", f"paths.raw_dir={tmp_path}", *OLD_FRICTION]))
    summary = record_episode(cfg, 0)
    assert summary.success and summary.subtasks_completed == 12
    got = recording_digests(Path(summary.path))
    assert any(got == known for known in BALLS_TEST_EPISODE_BY_CPU.values()), (
        f"balls_000's digests {got} match no known CPU's set {BALLS_TEST_EPISODE_BY_CPU}: the recording changed, or "
        "this is a CPU whose rounding differs (then check frames and annotations, record dadb935 there as the "
        "docstring says and add its set)"
    )


def test_the_digest_sees_a_changed_joint_sample(tmp_path):
    """The check can fail: one joint value changed by one ulp changes the joints' and the file's digests."""
    import numpy as np

    from bihil.record.synthetic import synthetic_recording
    from bihil.record.writer import write_episode_mcap

    def write(rec, name: str) -> Path:
        path = tmp_path / f"{name}.mcap"
        rec.metadata["recording_key"] = "0123456789abcdef"
        write_episode_mcap(path, rec)
        path.with_name(path.stem + ANNOTATION_SUFFIX).write_text("episode,start_s,end_s,instruction\n")
        return path

    a = write(synthetic_recording("balls_000"), "a")
    rec = synthetic_recording("balls_000")
    pos = rec.joints["follower"]["position"]
    pos[10, 2] = np.nextafter(pos[10, 2], np.inf)
    b = write(rec, "b")
    da, db = recording_digests(a), recording_digests(b)
    assert da["frames"] == db["frames"] and da["annotations"] == db["annotations"]
    assert da["joints"] != db["joints"] and da["file"] != db["file"]
