"""The arm: a 4-revolute-joint + gripper manipulator modelled on ROBOTIS' OpenMANIPULATOR-X, as MJCF.

Joints (all torque-driven): `joint1` base yaw, `joint2` shoulder pitch, `joint3` elbow pitch, `joint4`
wrist pitch, `gripper` (the left finger's slide; the right finger mirrors it through an equality).
Zero pose: every link points straight up; a positive pitch tilts the arm forward (+x of the base).
The tool centre point (TCP) is the point between the finger pads, `tcp_offset` along the wrist link.

The same description builds the LEADER (no contact with anything, hidden from the scene's cameras) and
the FOLLOWER (in the scene, with a wrist camera).
"""

from __future__ import annotations

from dataclasses import dataclass, field

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "gripper")


@dataclass(frozen=True)
class ArmSpec:
    """Dimensions, inertias and limits close to the OpenMANIPULATOR-X (Dynamixel XM430-W350 servos)."""

    base_height: float = 0.077  # table to shoulder axis [m]
    upper_arm: float = 0.130  # shoulder to elbow [m]
    forearm: float = 0.124  # elbow to wrist [m]
    tcp_offset: float = 0.105  # wrist axis to the point between the finger pads [m]
    pad_length: float = 0.040  # finger pad length along the wrist link; the TCP is at its middle
    link_masses: tuple[float, ...] = (0.09, 0.13, 0.12, 0.10)  # link1..link4 (link4 with the gripper) [kg]
    finger_mass: float = 0.012  # [kg]
    link_radius: float = 0.014
    # Servo rotor inertia reflected through the gear (~1/353): dominates the joint-space inertia.
    armature: tuple[float, ...] = (0.008, 0.008, 0.006, 0.004, 0.05)
    damping: tuple[float, ...] = (0.01, 0.01, 0.01, 0.008, 0.2)  # viscous [N m s/rad] / [N s/m]
    frictionloss: tuple[float, ...] = (0.01, 0.01, 0.01, 0.008, 0.01)  # dry friction [N m] / [N]
    # Joint limits [rad] (gripper: half-opening beyond closed [m]).
    ranges: tuple[tuple[float, float], ...] = (
        (-2.8, 2.8),
        (-1.8, 1.6),
        (-0.6, 2.7),
        (-2.4, 2.4),
        (0.0, 0.026),
    )
    torque_limits: tuple[float, ...] = (4.1, 4.1, 4.1, 4.1, 8.0)  # XM430-W350 stall torque; gripper [N]
    pad_friction: tuple[float, float, float] = (1.5, 0.01, 0.001)
    pad_half_size: tuple[float, float, float] = (0.008, 0.003, 0.020)
    colors: dict[str, str] = field(
        default_factory=lambda: {"link": "0.85 0.85 0.88 1", "servo": "0.15 0.15 0.17 1", "pad": "0.2 0.2 0.2 1"}
    )


def arm_body_xml(spec: ArmSpec, prefix: str, pos: tuple[float, float, float], *, collide: bool, group: int) -> str:
    """The arm's kinematic tree as an MJCF <body>. `collide=False` makes every geom contact-free."""
    s = spec
    con = "" if collide else ' contype="0" conaffinity="0"'
    g = f' group="{group}"'
    r = s.link_radius
    m1, m2, m3, m4 = s.link_masses
    px, py, pz = s.pad_half_size
    fr = " ".join(str(v) for v in s.pad_friction)
    pad_z = s.tcp_offset  # pad centre on the wrist link axis = the TCP
    palm_z = s.tcp_offset - s.pad_length / 2 - 0.01

    def joint(i: int, kind: str, axis: str) -> str:
        name = ARM_JOINTS[i]
        lo, hi = s.ranges[i]
        return (
            f'<joint name="{prefix}{name}" type="{kind}" axis="{axis}" range="{lo} {hi}" limited="true" '
            f'armature="{s.armature[i]}" damping="{s.damping[i]}" frictionloss="{s.frictionloss[i]}"/>'
        )

    cam = (
        f'<camera name="{prefix}gripper_cam" pos="-0.035 0 0.03" xyaxes="0 -1 0 -1 0 0" fovy="80"/>' if collide else ""
    )
    link, servo, pad = s.colors["link"], s.colors["servo"], s.colors["pad"]
    return f"""
<body name="{prefix}base" pos="{pos[0]} {pos[1]} {pos[2]}">
  <geom type="cylinder" size="0.035 0.008" pos="0 0 0.008" rgba="{servo}" mass="0.3"{con}{g}/>
  <body name="{prefix}link1" pos="0 0 0.016">
    {joint(0, "hinge", "0 0 1")}
    <geom type="cylinder" size="{r + 0.004} {(s.base_height - 0.016) / 2}" pos="0 0 {(s.base_height - 0.016) / 2}"
          rgba="{servo}" mass="{m1}"{con}{g}/>
    <body name="{prefix}link2" pos="0 0 {s.base_height - 0.016}">
      {joint(1, "hinge", "0 1 0")}
      <geom type="capsule" fromto="0 0 0 0 0 {s.upper_arm}" size="{r}" rgba="{link}" mass="{m2}"{con}{g}/>
      <body name="{prefix}link3" pos="0 0 {s.upper_arm}">
        {joint(2, "hinge", "0 1 0")}
        <geom type="capsule" fromto="0 0 0 0 0 {s.forearm}" size="{r * 0.9}" rgba="{link}" mass="{m3}"{con}{g}/>
        <body name="{prefix}link4" pos="0 0 {s.forearm}">
          {joint(3, "hinge", "0 1 0")}
          <geom type="capsule" fromto="0 0 0 0 0 {palm_z}" size="{r * 0.8}" rgba="{servo}" mass="{m4 * 0.6}"{con}{g}/>
          <geom type="box" size="0.012 0.03 0.008" pos="0 0 {palm_z}" rgba="{servo}" mass="{m4 * 0.4}"{con}{g}/>
          <site name="{prefix}tcp" pos="0 0 {s.tcp_offset}" size="0.004" rgba="1 0 0 0.5" group="4"/>
          {cam}
          <body name="{prefix}finger_l" pos="0 0 {pad_z}">
            {joint(4, "slide", "0 1 0")}
            <geom name="{prefix}pad_l" type="box" size="{px} {py} {pz}" pos="0 {py} 0" rgba="{pad}"
                  mass="{s.finger_mass}" friction="{fr}" condim="4"{con}{g}/>
          </body>
          <body name="{prefix}finger_r" pos="0 0 {pad_z}">
            <joint name="{prefix}finger_r" type="slide" axis="0 -1 0" range="{s.ranges[4][0]} {s.ranges[4][1]}"
                   armature="{s.armature[4] / 10}" damping="{s.damping[4] / 10}"/>
            <geom name="{prefix}pad_r" type="box" size="{px} {py} {pz}" pos="0 {-py} 0" rgba="{pad}"
                  mass="{s.finger_mass}" friction="{fr}" condim="4"{con}{g}/>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""


def arm_actuator_xml(spec: ArmSpec, prefix: str) -> str:
    """One torque motor per joint, saturating at the servo's torque limit."""
    rows = []
    for name, lim in zip(ARM_JOINTS, spec.torque_limits, strict=True):
        rows.append(
            f'<motor name="{prefix}{name}" joint="{prefix}{name}" gear="1" ctrlrange="{-lim} {lim}" ctrllimited="true"/>'
        )
    return "\n".join(rows)


def arm_equality_xml(prefix: str) -> str:
    """The right finger mirrors the left (one gripper DOF, as the real rack-and-pinion gripper)."""
    return f'<joint joint1="{prefix}finger_r" joint2="{prefix}gripper" polycoef="0 1 0 0 0" solref="0.005 1"/>'
