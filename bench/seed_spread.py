"""One variant's success across training runs evaluated on the same trials (`bihil/eval/spread.py`).

    .venv/bin/python bench/seed_spread.py VARIANT NAME=EVAL_DIR [NAME=EVAL_DIR ...]

EVAL_DIR: a run's `runs/<task>/eval` (its `<VARIANT>/outcomes.csv` is read). Prints each run's successes, the mean
and range of the success rate, and how many trials 0, 1, ... of the runs succeed in: trials no run solves are hard
states, trials only some solve are the draw of the training.
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(argv: list[str]) -> None:
    from bihil.eval.report import read_outcomes_csv
    from bihil.eval.spread import seed_spread

    variant, *specs = argv
    runs = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep:
            sys.exit(f"seed_spread: {spec!r} is not NAME=EVAL_DIR")
        f = Path(path) / variant / "outcomes.csv"
        if not f.is_file():
            sys.exit(f"seed_spread: {f} does not exist (is {path} a runs/<task>/eval directory with {variant}?)")
        runs[name] = [r for r in read_outcomes_csv(f.read_text(), str(f)) if r["variant"] == variant]
    s = seed_spread(runs)
    for name, k in s.successes.items():
        print(f"{name}: {k} / {s.n_trials} ({100 * k / s.n_trials:.0f} %)")
    print(f"mean {100 * s.mean:.1f} %, range {100 * s.low:.0f}-{100 * s.high:.0f} %")
    print("trials by how many runs succeed in them: " + ", ".join(f"{k}: {n}" for k, n in enumerate(s.agreement)))


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(sys.argv[1:])
