"""Where a system's grasps land against the scripted hand's (bihil/eval/grasp_probe.py), on the evaluation's trials.

    .venv/bin/python bench/grasp_miss.py OUT.json SYSTEM TRIALS SECONDS [hydra overrides...]

TRIALS: N (the first N) or A:B (A .. B-1, e.g. ones a table does not use) of the evaluation's trial plan, in its
order (configuration by configuration). Runs those trials of SYSTEM (an `eval.variants` name: `oracle_high_bihil`
for a trained low level under the scripted high level, `oracle` for the control) on the evaluation's seed stream,
each cut at SECONDS of simulated time, one at a time, and writes every grasp the probe saw and each trial's outcome
to OUT.json; prints per subtask the median distance of the TCP from the scripted grasp when the gripper starts to
close, the share of closes that end on something (opening above a quarter of the open width), and across trials
whether the closes follow the object, configuration by configuration (`grasp_probe.follow_slopes`: a slope near 0
is a policy that goes to one spot wherever the object stands). Trained systems read their models from the runs
directory as `flows/evaluate.py` does (run it from the pipeline's directory).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

HELD_FRACTION = 0.25  # of the open width: a gripper that stops wider than this closed on something


def main(argv: list[str]) -> None:
    import numpy as np

    from bihil.config import compose_config, to_dict
    from bihil.eval.closed_loop import run_rollouts, trial_range
    from bihil.eval.grasp_probe import GraspProbe, follow_slopes
    from bihil.eval.stage import policies_for

    out, system, n, seconds, *overrides = argv
    cfg = to_dict(compose_config(overrides))
    cfg["eval"]["time_limit_s"] = float(seconds)
    trials = trial_range(cfg, system, n)
    rows = []
    for trial in trials:
        probe = GraspProbe(cfg)
        (r,) = run_rollouts(cfg, policies_for(cfg, system, 1), [trial], watchers=[probe])
        rows.append({"configuration": trial.configuration, "trial": trial.trial, "seed": trial.seed,
                     "completed": r.completed, "events": probe.summary()})  # fmt: skip
        print(f"{trial.configuration} trial {trial.trial} seed {trial.seed}: {len(r.completed)} subtasks; closes: "
              + ", ".join(f"{e['subtask']} {e['dist_mm']:.0f} mm" for e in probe.summary()), flush=True)  # fmt: skip
    Path(out).write_text(json.dumps({"system": system, "seconds": float(seconds), "trials": rows}, indent=1))
    by_sub: dict[str, list[dict]] = {}
    for row in rows:
        for e in row["events"]:
            by_sub.setdefault(e["subtask"], []).append(e)
    print(
        f"{system}, {len(rows)} trials of {seconds} s: subtask, closes, median TCP-grasp distance at the close "
        "[mm] (dx, dy, dz), median closest before it, opening angle error [deg], closes that held something"
    )
    for sub, evs in by_sub.items():

        def med(key: str, evs: list[dict] = evs) -> str:
            vals = [e[key] for e in evs if e[key] is not None]
            return f"{float(np.median(vals)):.1f}" if vals else "-"  # "-": a 4-DOF arm has no opening angle

        held = sum(1 for e in evs if (e["final_opening"] or 0.0) > HELD_FRACTION * e["grip_open"])
        print(
            f"  {sub}: {len(evs)}, {med('dist_mm')} ({med('dx_mm')}, {med('dy_mm')}, {med('dz_mm')}), "
            f"{med('closest_mm')}, {med('opening_deg')}, {held} / {len(evs)}"
        )
        # Per configuration: where one swaps the objects, slopes over both would count the swap as following.
        for conf in sorted({row["configuration"] for row in rows}):
            first = [next(e for e in row["events"] if e["subtask"] == sub) for row in rows
                     if row["configuration"] == conf and any(e["subtask"] == sub for e in row["events"])]  # fmt: skip
            slopes = follow_slopes(first)
            if slopes:
                print(f"    {conf}, first close a trial ({len(first)}), across trials (base x, y): grasp spread / TCP "
                      "spread [mm], slope of TCP on grasp (1: follows the object, 0: one spot): "
                      + "; ".join(f"{a} {v['grasp_std_mm']:.1f} / {v['tcp_std_mm']:.1f}, {v['slope']:.2f}"
                                  for a, v in slopes.items()))  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) < 5:
        sys.exit(__doc__)
    main(sys.argv[1:])
