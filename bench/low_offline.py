"""A trained low level's held-out errors subtask by subtask and arm by arm, the model fed the demonstrations (no
closed loop): does it know which arm works when?

    .venv/bin/python bench/low_offline.py [VARIANT] [hydra overrides...]

Run from the pipeline's directory (its `runs/<task>/low/<VARIANT>/policy.pt` and processed dataset; VARIANT
defaults to bihil). Reads the held-out split at every 10th step and prints, per subtask (the sample's instruction)
and follower arm: samples, the prior's (z = 0) mean angle error over the chunk [rad], and how far the arm moves
by the chunk's end, predicted against demonstrated (mean |angle| change [rad]): an arm the demonstrations hold
still has both near zero.
"""

from __future__ import annotations

import sys
from collections import defaultdict

import numpy as np


def main(argv: list[str]) -> None:
    import torch

    from bihil.config import compose_config, to_dict
    from bihil.data.layout import DatasetLayout
    from bihil.embed.stage import instruction_embeddings
    from bihil.policy.low_level import load_policy
    from bihil.train.low_level import batch_inputs, default_run_dir
    from bihil.train.low_level_dataset import load_split

    variant = argv[0] if argv and "=" not in argv[0] else "bihil"
    overrides = argv[1:] if argv and "=" not in argv[0] else argv
    torch.set_num_threads(1)
    cfg = to_dict(compose_config(overrides))
    low = {**cfg["low"], "variant": variant}
    layout = DatasetLayout.from_config(cfg)
    emb = instruction_embeddings(cfg, layout)
    val = load_split(layout, "val", low, emb, 10)
    policy = load_policy(default_run_dir(cfg, variant) / "policy.pt").eval()
    subtasks = cfg["task"]["subtasks"]
    sub_of_text = {s["instruction"]: s["name"] for s in subtasks}
    texts = val.instructions()
    per_arm = val.n_joints // len(val.followers)
    found: dict[tuple[str, str], list[tuple[float, float, float]]] = defaultdict(list)
    with torch.no_grad():
        for start in range(0, len(val), 64):
            items = [val[k] for k in range(start, min(start + 64, len(val)))]
            batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
            prior = policy(**batch_inputs(batch))
            pred = policy.denormalize_actions(prior.actions, batch["state"]).numpy()
            target, pad, state = batch["actions"].numpy(), batch["is_pad"].numpy(), batch["state"].numpy()
            for n in range(len(items)):
                sub = sub_of_text.get(texts[start + n], "?") if texts[start + n] else "-"
                keep = ~pad[n]
                if not keep.any():  # every target past the copy's end or in an excluded try: nothing to compare
                    continue
                for a, arm in enumerate(val.followers):
                    sl = slice(a * per_arm, (a + 1) * per_arm)
                    p, t = pred[n, keep][:, sl], target[n, keep][:, sl]
                    found[(sub, arm)].append(
                        (
                            float(np.abs(p - t).mean()),
                            float(np.abs(p[-1] - state[n, sl]).mean()),
                            float(np.abs(t[-1] - state[n, sl]).mean()),
                        )
                    )
    order = {s["name"]: i for i, s in enumerate(subtasks)}
    print(f"{cfg['task']['name']} {variant}, held-out samples every 10th step: subtask, arm, samples, angle MAE [rad], "
          "motion by the chunk's end predicted / demonstrated [rad]")  # fmt: skip
    for (sub, arm), vals in sorted(found.items(), key=lambda kv: (order.get(kv[0][0], 99), kv[0][1])):
        err, pm, tm = np.mean(vals, axis=0)
        print(f"  {sub:22s} {arm:16s} {len(vals):5d}  {err:.4f}  {pm:.4f} / {tm:.4f}")


if __name__ == "__main__":
    main(sys.argv[1:])
