"""Config of where the convert stage's recordings come from (`conf/source/`, `bihil/data/sources.py`).

`sim`: our own recordings (`foxglove.JointStates` / `foxglove.CompressedImage`, docs/contracts.md).
`ros2`: ROS 2 bags (MCAP, CDR) of a real leader-follower rig, read through a topic map
(`bihil/data/ros2.py`). `source_config` builds the dataclasses from a plain dict and refuses unknown keys,
as Hydra's structured config does when the file is composed."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from omegaconf import MISSING

SOURCE_KINDS = ("sim", "ros2")
EFFORT_UNITS = ("torque", "current")
STAMPS = ("header", "log")


@dataclass
class Ros2ArmConfig:
    """One arm's `sensor_msgs/msg/JointState` topic."""

    topic: str = MISSING
    # The joint order written to the dataset. The bag's `name` field may list them in any order (ROS's
    # joint_state_broadcaster does not promise one); each message is reordered by name, and a name missing
    # or extra is an error.
    joint_names: list[str] = MISSING
    # `torque`: `effort` is N m (N for a prismatic joint, e.g. a gripper), written as it is.
    # `current`: `effort` is motor current [A], multiplied by `torque_constant` per joint [N m/A or N/A].
    effort_unit: str = "torque"
    torque_constant: list[float] = field(default_factory=list)


@dataclass
class Ros2Config:
    # arm -> its joint-state topic. Arm names: `leader`, `follower` (unimanual) or `<side>/leader`,
    # `<side>/follower` (bimanual); the dataset's columns spell them with `/` -> `_` (`left_leader_position`).
    arms: dict[str, Ros2ArmConfig] = field(default_factory=dict)
    cameras: dict[str, str] = field(default_factory=dict)  # camera -> its CompressedImage (JPEG) topic
    # Which time a message is at: `header` = its header.stamp (when the rig sampled it), `log` = the
    # MCAP log time (when the recorder received it; transport latency jitters it).
    stamp: str = "header"
    # The grids the dataset is on: the task's joint rate (1 / sim.timestep = 1 kHz) and camera rate. Each
    # topic must run at its grid's rate.
    joint_rate_hz: float = 1000.0
    camera_rate_hz: float = 100.0
    # A topic's rate (1 / median period) may differ from its grid's by this fraction. Not measured on a
    # rig (none is at hand): a 1 kHz loop that misses 5 % of its deadlines still has the nominal median.
    rate_tolerance: float = 0.05
    # The longest period between consecutive messages that resampling bridges, in nominal periods:
    # joint states are interpolated across up to 4 dropped messages, a camera frame may stand in for its
    # neighbour once (one dropped frame). Longer gaps refuse the bag.
    joint_max_gap_periods: float = 5.0
    camera_max_gap_periods: float = 2.5
    # Decode every N-th selected camera frame with OpenCV (1: all) to prove it is an image; every frame is
    # checked for the JPEG start/end markers. Decoding costs ~0.5 ms a 128x96 frame (400 in 0.23 s, profiled on
    # the loaded 2-core development machine, 2026-12-16).
    decode_every: int = 1
    # Facts a bag does not hold, for a bag without an `episode` metadata record (the name and JSON values
    # our recordings use; keys: configuration, success, seed, subtasks_completed).
    configuration: str = ""  # one of the task's configurations; empty: the bag must say
    success: bool = True  # a demonstration kept for training is one the operator finished


@dataclass
class SourceConfig:
    kind: str = "sim"  # sim | ros2
    ros2: Ros2Config = field(default_factory=Ros2Config)


def _build(cls: type, values: Any, where: str) -> Any:
    if isinstance(values, cls):
        return values
    if not isinstance(values, dict):
        raise ValueError(f"{where}: expected a mapping, got {type(values).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(known)}")
    return cls(**values)


def source_config(values: dict[str, Any] | SourceConfig) -> SourceConfig:
    """A `SourceConfig` from the composed config's `convert.source` (a dict) or itself; checked."""
    if isinstance(values, SourceConfig):
        src = values
    else:
        src = _build(SourceConfig, values, "convert.source")
        r = _build(Ros2Config, src.ros2 if isinstance(src.ros2, dict) else vars(src.ros2), "convert.source.ros2")
        r.arms = {a: _build(Ros2ArmConfig, v, f"convert.source.ros2.arms.{a}") for a, v in r.arms.items()}
        src.ros2 = r
    check_source_config(src)
    return src


def _arm_ok(arm: str) -> bool:
    parts = arm.split("/")
    return parts[-1] in ("leader", "follower") and len(parts) <= 2 and all(parts)


def check_source_config(src: SourceConfig) -> None:
    """ValueError naming the key that is wrong."""
    if src.kind not in SOURCE_KINDS:
        raise ValueError(f"convert.source.kind = {src.kind!r}: expected one of {SOURCE_KINDS}")
    if src.kind != "ros2":
        return
    r, at = src.ros2, "convert.source.ros2"
    if not r.arms:
        raise ValueError(f"{at}.arms is empty: map each arm to its JointState topic")
    if not r.cameras:
        raise ValueError(f"{at}.cameras is empty: map each camera to its CompressedImage topic")
    if r.stamp not in STAMPS:
        raise ValueError(f"{at}.stamp = {r.stamp!r}: expected one of {STAMPS}")
    for key in ("joint_rate_hz", "camera_rate_hz", "rate_tolerance", "joint_max_gap_periods", "camera_max_gap_periods"):
        if not getattr(r, key) > 0:
            raise ValueError(f"{at}.{key} = {getattr(r, key)!r} must be positive")
    if r.decode_every < 1:
        raise ValueError(f"{at}.decode_every = {r.decode_every} must be >= 1")
    topics = [a.topic for a in r.arms.values()] + list(r.cameras.values())
    dup = sorted({t for t in topics if topics.count(t) > 1})
    if dup:
        raise ValueError(f"{at}: topic(s) {dup} mapped twice")
    for arm, a in r.arms.items():
        if not _arm_ok(arm):
            raise ValueError(f"{at}.arms: arm {arm!r}: expected leader, follower or <side>/leader, <side>/follower")
        if not a.joint_names or len(set(a.joint_names)) != len(a.joint_names):
            raise ValueError(f"{at}.arms.{arm}.joint_names = {list(a.joint_names)}: must be non-empty and distinct")
        if a.effort_unit not in EFFORT_UNITS:
            raise ValueError(f"{at}.arms.{arm}.effort_unit = {a.effort_unit!r}: expected one of {EFFORT_UNITS}")
        if a.effort_unit == "current" and len(a.torque_constant) != len(a.joint_names):
            raise ValueError(
                f"{at}.arms.{arm}.torque_constant has {len(a.torque_constant)} values for "
                f"{len(a.joint_names)} joints (effort_unit=current needs one per joint)"
            )
