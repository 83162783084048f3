"""Where each evaluated trial's objects stood, beside its outcome: which positions a system fails at.

    .venv/bin/python bench/trial_facts.py EVAL_DIR VARIANT [hydra overrides...]

EVAL_DIR: a run's `runs/<task>/eval` (its `<VARIANT>/outcomes.csv` is read). Each trial's world is rebuilt from its
configuration and seed (`SimWorld(..., render=False)`, no physics step) with the config the overrides compose, so pass
the evaluation's own task and `task.scene` overrides. Prints one line a trial: configuration, trial, subtasks
completed, outcome, then every randomised position of `scene.facts` (the task's own keys, e.g. `balls_xy.green`) in
mm; the trial's seed in outcomes.csv must match the seed the config derives (`bihil/seeds.py`), else it stops.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

SKIP_FACTS = ("configuration", "scene")  # the configuration is printed anyway; `scene` holds the fixed parameters


def positions(facts: dict[str, Any], prefix: str = "") -> dict[str, list[float]]:
    """The numeric lists of a scene's facts, by dotted key, in mm."""
    out: dict[str, list[float]] = {}
    for k, v in facts.items():
        if not prefix and k in SKIP_FACTS:
            continue
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(positions(v, key + "."))
        elif isinstance(v, list | tuple) and v and all(isinstance(x, int | float) for x in v):
            out[key] = [1000.0 * float(x) for x in v]
    return out


def main(argv: list[str]) -> None:
    from bihil.config import compose_config, to_dict
    from bihil.eval.report import read_outcomes_csv
    from bihil.seeds import eval_seed
    from bihil.sim.episode import SimWorld

    eval_dir, variant, *overrides = argv
    f = Path(eval_dir) / variant / "outcomes.csv"
    if not f.is_file():
        sys.exit(f"trial_facts: {f} does not exist (is {eval_dir} a runs/<task>/eval directory with {variant}?)")
    rows = [r for r in read_outcomes_csv(f.read_text(), str(f)) if r["variant"] == variant]
    cfg = to_dict(compose_config(overrides))
    confs = list(cfg["task"]["configurations"])
    for r in rows:
        conf, trial, seed = str(r["configuration"]), int(r["trial"]), int(r["seed"])
        if eval_seed(cfg, confs.index(conf), trial) != seed:
            sys.exit(
                f"trial_facts: {f}: {conf} trial {trial} has seed {seed}, the config derives another: pass the "
                "evaluation's eval.seed_stream / eval.seed"
            )
        facts = SimWorld(cfg, conf, seed, render=False).scene.facts
        where = "  ".join(f"{k} " + ",".join(f"{x:.1f}" for x in v) for k, v in positions(facts).items())
        print(f"{conf} {trial}: {r['n_completed']}/{r['n_subtasks']} {r['end']}  {where}", flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(sys.argv[1:])
