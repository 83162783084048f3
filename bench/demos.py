"""Scripted demonstrations over many seeds: which subtasks each completes, without cameras.

    .venv/bin/python bench/demos.py N|START:STOP [hydra overrides...]   (e.g. `50 task=cups`; profile: quick)

Runs the recorder's episodes 0..N-1, or START..STOP-1 (the same configuration and seed as `flows/record.py`
gives episode i),
simulation only, and prints one JSON line per episode as it finishes (subtasks completed, the first one
missed, the failure, the episode length, CPU seconds), then the share that completed every subtask and how
often each subtask was the first one missed."""

from __future__ import annotations

import json
import os
import sys
import time
from collections import Counter

os.environ.setdefault("MUJOCO_GL", "egl")


def main(episodes: range, overrides: list[str]) -> None:
    from bihil.config import compose_config, to_dict
    from bihil.record.recorder import demo_config, episode_plan
    from bihil.sim.episode import run_episode

    cfg = to_dict(compose_config(["profile=quick", *overrides]))
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    missed: Counter[str] = Counter()
    complete = 0
    for i in episodes:
        ep_id, configuration, seed = episode_plan(cfg, i)
        cpu0 = time.process_time()
        r = run_episode(demo_config(cfg), ep_id, configuration, seed, render=False)
        first_missed = names[len(r.completed)] if len(r.completed) < len(names) else None
        complete += r.success
        if first_missed:
            missed[first_missed] += 1
        row = {
            "episode": ep_id,
            "completed": len(r.completed),
            "first_missed": first_missed,
            "failure": r.failure,
            "length_s": round(float(r.spans[-1].end_s) if r.spans else 0.0, 2),
            "cpu_s": round(time.process_time() - cpu0, 1),
        }
        print(json.dumps(row), flush=True)
    print(f"{complete}/{len(episodes)} completed all {len(names)} subtasks; first missed: {dict(missed)}", flush=True)


if __name__ == "__main__":
    spec = sys.argv[1] if len(sys.argv) > 1 else ""
    bounds = spec.split(":")
    if not all(b.isdigit() for b in bounds) or len(bounds) > 2 or not spec:
        sys.exit(__doc__)
    main(range(int(bounds[0])) if len(bounds) == 1 else range(int(bounds[0]), int(bounds[1])), sys.argv[2:])
