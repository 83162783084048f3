"""The 4-revolute-joint + gripper arm modelled on ROBOTIS' OpenMANIPULATOR-X: the dimensions and limits its
closed-form kinematics (bihil.sim.kinematics) use. The arm itself is assets/omx.xml (bihil.sim.robot.OmxArm);
tests/test_sim.py checks the two agree (TCP position, joint ranges, torque limits).

Joints: `joint1` base yaw, `joint2` shoulder pitch, `joint3` elbow pitch, `joint4` wrist pitch, `gripper`
(the left finger's slide; the right finger mirrors it). Zero pose: every link points straight up; a positive
pitch tilts the arm forward (+x of the base). The tool centre point (TCP) is the point between the finger
pads, `tcp_offset` along the wrist link.
"""

from __future__ import annotations

from dataclasses import dataclass

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "gripper")


@dataclass(frozen=True)
class ArmSpec:
    """The kinematic dimensions and limits of assets/omx.xml (OpenMANIPULATOR-X, Dynamixel XM430-W350 servos);
    masses, armature and friction live in the MJCF file only."""

    base_height: float = 0.077  # table to shoulder axis [m]
    upper_arm: float = 0.130  # shoulder to elbow [m]
    forearm: float = 0.124  # elbow to wrist [m]
    tcp_offset: float = 0.105  # wrist axis to the point between the finger pads [m]
    pad_length: float = 0.040  # finger pad length along the wrist link; the TCP is at its middle
    # Joint limits [rad] (gripper: half-opening beyond closed [m]).
    ranges: tuple[tuple[float, float], ...] = (
        (-2.8, 2.8),
        (-1.8, 1.6),
        (-0.6, 2.7),
        (-2.4, 2.4),
        (0.0, 0.026),
    )
    torque_limits: tuple[float, ...] = (4.1, 4.1, 4.1, 4.1, 8.0)  # XM430-W350 stall torque; gripper [N]
