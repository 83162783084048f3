"""4-Peg-in-Hole: how often the scripted demonstrations complete, and what the force channel does for insertion.

    .venv/bin/python bench/pegs.py OUT.jsonl FIRST COUNT [--unilateral] [hydra overrides...]

Runs episodes FIRST .. FIRST+COUNT-1 of `task=pegs` (the recorder's seeds, `profile=test` unless overridden),
without cameras (the checks do not look at images), and appends one JSON line per episode to OUT.jsonl: the
subtasks completed, the failure, the episode length, and per peg the peak total normal force between the peg
and the board (sampled at the checks' rate, `sim.camera.rate_hz`). `--unilateral` teleoperates without the
force channel: a free leader and a position-servo follower (bihil/sim/unilateral.py), the comparison the paper
draws. `summarise OUT.jsonl` prints the table.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def run(out: Path, first: int, count: int, overrides: list[str]) -> None:
    import mujoco
    import numpy as np

    from bihil.config import compose_config, to_dict
    from bihil.record.recorder import demo_config, episode_plan
    from bihil.sim import episode, pegs
    from bihil.sim.episode import run_episode
    from bihil.sim.unilateral import UnilateralController

    unilateral = "--unilateral" in overrides
    overrides = [o for o in overrides if o != "--unilateral"]
    if unilateral:
        episode.BilateralController = UnilateralController  # the loop builds one controller per pair by this name

    cfg = to_dict(compose_config(["task=pegs", "profile=test", *overrides]))
    peaks: dict[str, float] = {}
    original = pegs.failure_check

    def failure_with_forces(model, scene):
        state = pegs.peg_state(model, scene)
        board = model.body("board").id
        fallen = original(model, scene)
        f6 = np.zeros(6)

        def check(data):
            per_peg = dict.fromkeys(state.names, 0.0)
            for i in range(data.ncon):
                a, b = data.contact.geom[i]
                pa, pb = state.geom_peg[a], state.geom_peg[b]
                other = b if pa >= 0 else a
                peg = pa if pa >= 0 else pb
                if peg >= 0 and model.geom_bodyid[other] == board:
                    mujoco.mj_contactForce(model, data, i, f6)
                    per_peg[state.names[peg]] += float(f6[0])
            for n, f in per_peg.items():
                peaks[n] = max(peaks.get(n, 0.0), f)
            return fallen(data)

        return check

    pegs.failure_check = failure_with_forces
    for index in range(first, first + count):
        ep_id, conf, seed = episode_plan(cfg, index)
        peaks.clear()
        t0 = time.perf_counter()
        r = run_episode(demo_config(cfg), ep_id, conf, seed, render=False)
        row = {
            "index": index,
            "seed": seed,
            "overrides": overrides,
            "control": "unilateral" if unilateral else "bilateral",
            "completed": r.completed,
            "n_subtasks": len(cfg["task"]["subtasks"]),
            "failure": r.failure,
            "duration_s": round(float(r.t[-1]), 2),
            "peak_force_n": {k: round(v, 2) for k, v in peaks.items()},
            "wall_s": round(time.perf_counter() - t0, 1),
        }
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)


def summarise(path: Path) -> None:
    import numpy as np

    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if not rows:
        raise SystemExit(f"{path}: no episodes")
    n_sub = rows[0]["n_subtasks"]
    names = None
    ok = sum(len(r["completed"]) == n_sub and r["failure"] is None for r in rows)
    print(f"{path}: {len(rows)} episodes, {ok} complete ({100 * ok / len(rows):.0f} %)")
    furthest: dict[int, int] = {}
    for r in rows:
        furthest[len(r["completed"])] = furthest.get(len(r["completed"]), 0) + 1
    print("subtasks completed -> episodes:", dict(sorted(furthest.items())))
    durations = [r["duration_s"] for r in rows if len(r["completed"]) == n_sub]
    if durations:
        print(f"complete episodes: {min(durations):.1f}-{max(durations):.1f} s, median {np.median(durations):.1f} s")
    names = list(rows[0]["peak_force_n"])
    for n in names:
        f = np.array([r["peak_force_n"].get(n, 0.0) for r in rows])
        inserted = sum(f"insert_{n}" in r["completed"] for r in rows)
        print(
            f"  {n:12s} inserted {inserted}/{len(rows)}; peak peg-board force median {np.median(f):.1f} N, "
            f"max {f.max():.1f} N"
        )
    fails = [r["failure"] for r in rows if r["failure"]]
    if fails:
        print("failures:", fails)


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "summarise":
        summarise(Path(sys.argv[2]))
    elif len(sys.argv) >= 4:
        run(Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4:])
    else:
        raise SystemExit(__doc__)
