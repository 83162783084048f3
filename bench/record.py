"""Recording speed: real-time factor of a demonstration with cameras on, against bare physics.

    .venv/bin/python bench/record.py [--task NAME] [hydra overrides...]      (default: quick profile, balls)

Prints, measured in this one run on one core: the recording's real-time factor (simulated seconds per
wall second, cameras on, MCAP written), the same episode with its cameras rendered inside the control loop
instead of after it, without cameras, bare `mj_step` of the same scene for the same number of steps, and
the ratios. Target: >= 10x real time at the quick profile on one core: the bench pins itself to the first
core it may use (Mesa's software GL renders in the calling thread, `sim.software_gl_threads=0`)."""

from __future__ import annotations

import os
import sys
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def main(overrides: list[str]) -> None:
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as the target says
    import mujoco

    from bihil.config import compose_config, to_dict
    from bihil.record.recorder import demo_config, record_episode
    from bihil.sim.episode import SimWorld, episode_seed, run_episode

    with tempfile.TemporaryDirectory() as tmp:
        # the demonstration's world for every part below, as record_episode simulates it (demo_config is idempotent)
        cfg = demo_config(to_dict(compose_config(["profile=quick", f"paths.raw_dir={tmp}", *overrides])))
        t0 = time.perf_counter()
        summary = record_episode(cfg, 0)  # simulate + render + JPEG + MCAP
        rec_wall = time.perf_counter() - t0
        sim_s = summary.duration_s

        t0 = time.perf_counter()
        run_episode(cfg, "bench", summary.configuration, summary.seed, render_inline=True)
        inline_wall = time.perf_counter() - t0  # simulation and cameras only: no MCAP

        t0 = time.perf_counter()
        run_episode(cfg, "bench", summary.configuration, summary.seed, render=False)
        nocam_wall = time.perf_counter() - t0

        world = SimWorld(cfg, summary.configuration, summary.seed, render=False)
        steps = int(round(sim_s / world.dt))
        t0 = time.perf_counter()
        for _ in range(steps):
            mujoco.mj_step(world.model, world.data)
        bare_wall = time.perf_counter() - t0

        # The cameras alone (render + JPEG, no physics) over the episode's frames, in a fresh world's start
        # pose: a floor under the recording's cost that no speed-up of the control loop removes.
        world = SimWorld(cfg, summary.configuration, summary.seed, render=True)
        frames = steps // world.camera_every
        t0 = time.perf_counter()
        for _ in range(frames):
            world.cameras.capture(world.data)
        cam_wall = time.perf_counter() - t0
        world.close()
    cam = cfg["sim"]["camera"]
    print(
        f"episode: {sim_s:.1f} s simulated, {steps} steps, cameras {cfg['task']['cameras']} "
        f"{cam['width']}x{cam['height']} at {cam['rate_hz']:.0f} Hz, {summary.bytes / 1e6:.1f} MB MCAP, "
        f"{summary.subtasks_completed}/{summary.n_subtasks} subtasks (seed {episode_seed(cfg['seed'], 0)})"
    )
    print(f"recording (cameras, MCAP): {rec_wall:7.2f} s wall  real-time factor {sim_s / rec_wall:6.1f}x")
    print(
        f"simulation, cameras inside the loop (no MCAP): {inline_wall:7.2f} s wall; the recording's simulation with "
        f"the cameras after the loop: {summary.wall_s:7.2f} s (x{summary.wall_s / inline_wall:.2f})"
    )
    print(f"simulation, no cameras:    {nocam_wall:7.2f} s wall  real-time factor {sim_s / nocam_wall:6.1f}x")
    print(f"bare mj_step:              {bare_wall:7.2f} s wall  real-time factor {sim_s / bare_wall:6.1f}x")
    print(
        f"ratio recording / bare physics: {rec_wall / bare_wall:.2f}; "
        f"no-camera loop / bare physics: {nocam_wall / bare_wall:.2f}; "
        f"cameras+MCAP share of the recording: {(rec_wall - nocam_wall) / rec_wall:.0%}"
    )
    print(
        f"cameras alone (render + JPEG, {frames} frames of {len(cfg['task']['cameras'])} cameras): {cam_wall:7.2f} s "
        f"wall, {1e3 * cam_wall / frames:.2f} ms a frame; with the bare physics the best real-time factor is "
        f"{sim_s / (cam_wall + bare_wall):.1f}x"
    )
    print(
        f"target >= 10x real time on one core (core {min(os.sched_getaffinity(0))}): "
        f"{'met' if sim_s / rec_wall >= 10 else 'NOT met'}"
    )


def _overrides(argv: list[str]) -> list[str]:
    """`--task cups` is `task=cups`; everything else passes to Hydra as it is."""
    out, args = [], iter(argv)
    for a in args:
        if a == "--task":
            name = next(args, None)
            if not name:
                raise SystemExit("bench/record.py: --task needs a task name (a conf/task/*.yaml)")
            out.append(f"task={name}")
        elif a.startswith("--task="):
            out.append(f"task={a.removeprefix('--task=')}")
        else:
            out.append(a)
    return out


if __name__ == "__main__":
    main(_overrides(sys.argv[1:]))
