"""Config of the simulator, the bilateral controller, cameras and the scripted operator."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING


@dataclass
class SubtaskConfig:
    name: str = MISSING  # short id, e.g. "open_top_drawer"
    instruction: str = MISSING  # natural-language instruction, as an annotator would write it


@dataclass
class TaskConfig:
    name: str = MISSING
    sim_module: str = MISSING  # python module under bihil.sim that builds the scene and the operator plan
    cameras: list[str] = field(default_factory=list)
    configurations: list[str] = field(default_factory=list)
    subtasks: list[SubtaskConfig] = field(default_factory=list)
    time_limit_s: float = 120.0  # an episode (recording or evaluation) that runs past this is cut off
    scene: dict[str, Any] = field(default_factory=dict)  # task-specific scene parameters, read by sim_module


@dataclass
class ControllerConfig:
    """4-channel acceleration-based bilateral control (docs/simulation.md). Gains act in the normalised space."""

    kp: float = 900.0  # position gain [1/s^2]
    kd: float = 60.0  # velocity gain [1/s]
    kf: float = 1.0  # force gain
    g_dob: float = 200.0  # DOB / RFOB low-pass cutoff [rad/s]
    g_vel: float = 400.0  # pseudo-differentiation cutoff for velocity [rad/s]
    # Scale of the friction model the RFOB subtracts, relative to the MJCF friction (1 = identified exactly).
    friction_model_scale: float = 1.0


@dataclass
class CameraConfig:
    width: int = 128
    height: int = 96
    rate_hz: float = 100.0
    jpeg_quality: int = 90


@dataclass
class OperatorConfig:
    """The scripted human: a hand holding the leader with a soft joint impedance along a plan."""

    # Hand impedance per arm model (bihil.sim.robot: `ArmModel.name`), one value per joint, gripper last:
    # [N m/rad] and [N m s/rad] for the arm, [N/m] and [N s/m] for the gripper. "alpha" (ALPHA-alpha, 6-DOF):
    # stiffer at the shoulder and elbow, which carry the longer, heavier arm; the hand lags its plan by ~10 mrad RMS
    # and the followers track to ~0.1 mrad (tests/test_alpha_arm.py, 2026-12-16).
    stiffness: dict[str, list[float]] = field(
        default_factory=lambda: {"omx": [6.0, 8.0, 6.0, 3.0, 40.0], "alpha": [10.0, 12.0, 10.0, 4.0, 4.0, 2.0, 40.0]}
    )
    damping: dict[str, list[float]] = field(
        default_factory=lambda: {"omx": [0.4, 0.5, 0.4, 0.2, 2.0], "alpha": [0.6, 0.8, 0.6, 0.2, 0.2, 0.1, 2.0]}
    )
    speed: float = 1.2  # scales every segment's duration by 1/speed (1.2: episodes of about a minute)
    speed_jitter: float = 0.15  # relative spread of segment durations, episode to episode
    pause_s: list[float] = field(default_factory=lambda: [0.2, 0.8])  # min/max pause between subtasks
    converge_tol: float = 0.03  # [rad] the hand moves on once the leader is this close to the plan
    converge_timeout_s: float = 3.0  # ... or after this long waiting at a waypoint
    grip_force: float = 1.5  # [N] the hand's squeeze on the leader's gripper (the follower grips as hard)
    settle_s: float = 1.0  # the recording runs on this long after the last subtask
    # A hand that wobbles off its plan while it moves (DART-style perturbation, 0: off): an Ornstein-Uhlenbeck
    # offset on the joint targets, of this stationary spread [rad] and correlation time, driven during the
    # first 60 % of each free move with the gripper open and fading (same time constant) otherwise. The
    # demonstrations then show the leader drifting off and coming back to the plan: the states a policy
    # reaches when its own errors add up. Measured on balls, quick profile (docs/results.md): the systems with
    # the command-only low level opened the top drawer in 20 / 20 trials with it (and the new camera), 10-20 %
    # before; 43 of 44 seeded demonstrations succeeded at 0.03 rad, 5 of 8 at 0.05 rad.
    wobble_rad: float = 0.03
    wobble_tau_s: float = 0.3
    # The same offset [rad] driven while a hand holds its leader still with the gripper open and the coming
    # subtask does not name it (0: off): the arm with no part in a subtask is not held perfectly still, and the
    # demonstrations show it drifting and coming back. Off by default, 0.02 for cups (conf/task_profile/
    # cups_quick.yaml): without it a trained cups low level let its idle arm drift off home (docs/results.md).
    wobble_idle_rad: float = 0.0
    # The same offset [rad] driven during the first 60 % of a free move with the gripper closed (a carry), fading
    # as above (0: off, the default: the hand carries steadily). Without it no demonstration shows a carried peg
    # or cup off its path: the hand is on it at every phase, so what the gripper camera shows at a phase is
    # the same in every demonstration, and nothing there ties a carry's end to what that camera sees
    # (bench/low_swap.py: the pegs low level's target follows that camera by 0.00). Pegs at 0.02, with the steady
    # approach to the rim (Waypoint.steady; 34 of 42 demonstrations complete without it, 40 with it): the learned
    # insertion misses by a median 7.8 mm (none within the chamfer), its peg follows the hole with slopes 0.45 /
    # 0.00 (0.51 / -0.09 without the wobble); cups at 0.01: first / second nesting 19 / 2 of 20 against 16 / 5
    # (docs/results.md, 2026-12-25, one training run each): off.
    wobble_carry_rad: float = 0.0
    # A person who sees that a subtask did not work (the drawer still shut after the pull, the ball still on the
    # table) tries it again: this many more times per subtask, the subtask's moves from the start, while every
    # earlier subtask is done (0: never; the demonstration goes on as if it had worked). A subtask that works
    # the first time is not touched, so a recording without a miss is the same either way.
    retries: int = 0
    # Recovery in the demonstrations: the first try of a subtask whose task plans a fumble (balls: each pick, the
    # fingers shut `fumble_rise_m` above the grasp, on nothing) runs the fumble with this probability, and the
    # retry (needs retries >= 1) runs the plan. The annotated segment spans both tries, so the high level sees an
    # empty lift still labelled "pick", and the low level the way back to the object. 0: never. The evaluation's
    # scripted oracle never fumbles (bihil/eval/policies.py). Off: balls at 0.3 (16 of 66 picks fumbled), Bi-HIL
    # 0 / 40 on stream 20261224 against 19 / 40 without, 38 of the 40 stopping at the first pick (docs/results.md,
    # 2026-12-24): the low level learns the fumble too and shuts its fingers ~26 mm above the ball. Since then the
    # fumbled tries are the recording's `excluded_s` and no low-level target: 14 / 40 on the same trials, the white
    # ball's pick holding but the green one's failing (docs/results.md, 2026-12-24 day). A fresh recording, three
    # training seeds, stream 20261231: 3 / 6 / 5 of 40 against 28 for the clean default, the green pick missed in
    # 16-19 of 40 (docs/results.md, 2026-12-24 from 18:03).
    fumble_prob: float = 0.0
    fumble_rise_m: float = 0.03
    # A person lines up what they hold over where it goes: a task whose subtasks can plan as they start
    # (pegs: each insertion from where the peg actually sits in the fingers, shifted or turned while they
    # closed) does so (false: every move as planned when the episode began).
    realign: bool = True


@dataclass
class SimConfig:
    timestep: float = 0.001  # control and joint-logging period (1 kHz)
    integrator: str = "implicitfast"
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    position_jitter_m: float = 0.01  # seeded randomisation of object positions
    # The demonstrations' jitter instead (null: position_jitter_m), for the recording only; the evaluation, the
    # aggregation's rollouts and select_low keep position_jitter_m, the task's. A person recording can spread
    # the objects wider than the task does, so that where the object stands costs the low level's mean reach
    # more than it gains (with +-10 mm the learned pegs and cups grasps did not follow the object: slopes
    # 0.03 / 0.00 and 0.05 / 0.07, docs/results.md 2026-12-22 and 2026-12-24 night).
    demo_position_jitter_m: float | None = None
    render_backend: str = "egl"  # MUJOCO_GL for offscreen rendering: egl | osmesa
    # Rasteriser threads of Mesa's software GL (LP_NUM_THREADS) when there is no GPU; 0 renders in the
    # calling thread: faster for these small frames (bench/record.py: 5.9x vs 4.8x real time) and one
    # core per recording process. Has no effect on a GPU's EGL.
    software_gl_threads: int = 0
