"""Where each follower's TCP goes in one closed-loop trial of a system, every 0.25 s: lay a trained low level's
trial beside the scripted oracle's on the same seed to see where and which arm leaves the demonstration.

    .venv/bin/python bench/arm_trace.py OUT.json SYSTEM TRIAL SECONDS [--bodies=NAME,...] [hydra overrides...]

SYSTEM: an `eval.variants` name (`oracle` for the scripted hand replayed through the autonomous path,
`oracle_high_bihil` for a trained low level under the scripted high level); TRIAL: its index in the evaluation's
trial plan (seed stream `eval.seed_stream`); the trial is cut at SECONDS of simulated time. Trained systems read
their models from the runs directory as `flows/evaluate.py` does (run it from the pipeline's directory). Writes
and prints rows of t [s], subtasks completed, and per arm pair the follower's TCP (x, y, z in the arm's base frame)
and gripper opening, in mm; beside it (`<pair>_cmd`) the same for the leader angles the policy last commanded (so a
follower that lags its command reads apart from a model that commands the wrong place); with `--bodies` each named
body's world position, in mm (e.g. `--bodies=middle_left,base_left` for two cups).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

EVERY_S = 0.25


def main(argv: list[str]) -> None:
    from bihil.config import compose_config, to_dict
    from bihil.eval import closed_loop
    from bihil.eval.closed_loop import run_rollouts, trial_plan
    from bihil.eval.stage import policies_for

    out, system, trial_i, seconds, *overrides = argv
    bodies = [b for o in overrides if o.startswith("--bodies=") for b in o.split("=", 1)[1].split(",") if b]
    overrides = [o for o in overrides if not o.startswith("--bodies=")]
    cfg = to_dict(compose_config(overrides))
    cfg["eval"]["time_limit_s"] = float(seconds)
    cfg["eval"]["trials_per_configuration"] = max(int(cfg["eval"]["trials_per_configuration"]), int(trial_i) + 1)
    trial = trial_plan(cfg, system)[int(trial_i)]
    rows: list[dict] = []
    commanded: dict = {}  # the leader angles of the last low-level command, every pair's in the recording's order

    def mm(values) -> list[float]:
        return [round(float(v) * 1000.0, 1) for v in values]

    def tcp_mm(arm, q) -> list[float]:  # the TCP (x, y, z in the arm's base frame) and the gripper opening
        return mm((*arm.fk(q[:-1])[:3], q[-1]))

    def watch(k: int, world) -> None:
        if k % max(1, round(EVERY_S / world.dt)):
            return
        row: dict = {"t": round(k * world.dt, 2), "completed": len(world.tracker.completed)}
        at = 0
        for name, ps in world.pairs.items():
            q = world.data.qpos[ps.follower.qpos]
            row[name] = tcp_mm(ps.pair.arm, q)
            if "position" in commanded:
                row[f"{name}_cmd"] = tcp_mm(ps.pair.arm, commanded["position"][at : at + len(q)])
            at += len(q)
        for b in bodies:
            row[b] = mm(world.data.body(b).xpos)
        rows.append(row)

    command = closed_loop.TrialLoop.command

    def record(loop, cmd) -> None:
        commanded["position"] = np.array(cmd.position, dtype=float)
        command(loop, cmd)

    closed_loop.TrialLoop.command = record  # a diagnostic: the trial's own loop, its commands read on the way
    try:
        (r,) = run_rollouts(cfg, policies_for(cfg, system, 1), [trial], watchers=[watch])
    finally:
        closed_loop.TrialLoop.command = command
    Path(out).write_text(json.dumps({"system": system, "trial": int(trial_i), "seed": trial.seed, "rows": rows}))
    print(f"{system} trial {trial_i} seed {trial.seed}: completed {list(r.completed)}")
    for row in rows:
        print(row)


if __name__ == "__main__":
    main(sys.argv[1:])
