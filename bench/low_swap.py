"""Which inputs a trained low level's target follows: one input of a demonstration frame swapped for another
episode's, at the same subtask and SPR level (no closed loop).

    .venv/bin/python bench/low_swap.py SUBTASK LEVELS [VARIANT] [hydra overrides...]

Run with the pipeline's config (its `runs/<task>/low/<VARIANT>/policy.pt` and processed dataset; VARIANT defaults to
bihil). SUBTASK is a subtask name of the task (e.g. `insert_rectangle`), LEVELS SPR levels (e.g. `2,5,8`). For each
split and level, one sample an episode (the first DABI row of that subtask at that level). For every ordered pair of
episodes (i, j): the demonstrated change of the target, dT = T_j - T_i (the leader angles at the chunk's last step, the
gripper left out), and the predicted change when only one input of i is taken from j: each camera alone, every camera,
the follower state, everything. The slope of the predicted change on dT over the pairs says how much of the
demonstrated difference that input carries into the prediction (1: all of it, 0: none); "everything" is how well the
predictions follow the targets across episodes at all. Held-out episodes ("val") were not trained on.
"""

from __future__ import annotations

import sys

import numpy as np

GRIPPER = -1  # the gripper is the last joint of every arm (docs/contracts.md): not a placement


def slope(pred: np.ndarray, target: np.ndarray) -> float:
    """Least-squares slope through the origin of pred on target (both flattened)."""
    den = float((target * target).sum())
    return float((pred * target).sum() / den) if den > 0 else float("nan")


def swap_slopes(predict, items: list[dict], cameras: list[str], angle_cols: np.ndarray) -> dict[str, float]:
    """`items`: one sample an episode (dicts of tensors as the dataset gives); `predict(batch) -> (B, chunk, A)` in
    physical units. Returns the slope of the predicted change on the demonstrated one, per swapped input."""
    import torch

    n = len(items)
    base = {k: torch.stack([it[k] for it in items]) for k in items[0]}
    p0 = predict(base)[:, -1, angle_cols]
    t = base["actions"][:, -1, angle_cols].numpy()
    ii, jj = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
    keep = ii != jj
    ii, jj = ii[keep], jj[keep]
    d_target = t[jj] - t[ii]
    swaps: dict[str, tuple[str, int | None]] = {f"camera {c}": ("images", k) for k, c in enumerate(cameras)}
    swaps |= {"every camera": ("images", None), "follower state": ("state", None), "everything": ("*", None)}
    out = {}
    for name, (key, cam) in swaps.items():
        batch = {k: v[ii].clone() for k, v in base.items()}
        for k in base if key == "*" else [key]:
            if k in ("actions", "is_pad"):
                continue
            if cam is None:
                batch[k] = base[k][jj].clone()
            else:
                batch[k][:, cam] = base[k][jj, cam]
        d_pred = predict(batch)[:, -1, angle_cols] - p0[ii]
        out[name] = slope(d_pred, d_target)
    images = base["images"].float() / 255.0
    for k, c in enumerate(cameras):  # how different the camera's frames of two episodes are at this phase
        out[f"_image_change {c}"] = float((images[jj, k] - images[ii, k]).abs().mean())
    out["_rms_target_rad"] = float(np.sqrt((d_target**2).mean()))
    out["_pairs"] = int(len(ii))
    return out


def main(argv: list[str]) -> None:
    import torch

    from bihil.config import compose_config, to_dict
    from bihil.data.layout import DatasetLayout
    from bihil.embed.stage import instruction_embeddings
    from bihil.policy.low_level import load_policy
    from bihil.train.low_level import batch_inputs, default_run_dir
    from bihil.train.low_level_dataset import load_split

    subtask, levels, *rest = argv
    variant = rest[0] if rest and "=" not in rest[0] else "bihil"
    overrides = rest[1:] if rest and "=" not in rest[0] else rest
    torch.set_num_threads(1)
    cfg = to_dict(compose_config(overrides))
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    if subtask not in names:
        sys.exit(f"bench/low_swap.py: {subtask!r} is not a subtask of {cfg['task']['name']}: {names}")
    instruction = cfg["task"]["subtasks"][names.index(subtask)]["instruction"]
    low = {**cfg["low"], "variant": variant}
    layout = DatasetLayout.from_config(cfg)
    emb = instruction_embeddings(cfg, layout)
    policy = load_policy(default_run_dir(cfg, variant) / "policy.pt").eval()

    def predict(batch: dict) -> np.ndarray:
        with torch.no_grad():
            return policy.predict(**batch_inputs(batch)).numpy()

    print(
        f"{cfg['task']['name']} {variant}, {subtask}: slope of the predicted change of the chunk's last leader "
        "angles on the demonstrated one, one input swapped between episodes (1: carried over, 0: ignored)"
    )
    for split in ("train", "val"):
        ds = load_split(layout, split, low, emb, 1)
        per_arm = ds.n_joints // len(ds.leaders)
        angle_cols = np.array([a * per_arm + j for a in range(len(ds.leaders)) for j in range(per_arm - 1)])
        in_sub = ds.instructions() == instruction
        for level in (int(v) for v in levels.split(",")):
            picked: dict[str, int] = {}
            for k in np.flatnonzero(in_sub & (ds.spr_bin[ds.rows] == level)):
                picked.setdefault(str(ds.parent[ds.rows[k]]), int(k))
            if len(picked) < 2:
                print(f"  {split} level {level}: {len(picked)} episode(s) there, nothing to compare")
                continue
            items = [ds[k] for k in picked.values()]
            res = swap_slopes(predict, items, list(ds.frames.cameras), angle_cols)
            cols = ", ".join(f"{k} {v:.2f}" for k, v in res.items() if not k.startswith("_"))
            change = ", ".join(f"{k.split()[1]} {v:.3f}" for k, v in res.items() if k.startswith("_image_change"))
            print(f"  {split} level {level}: {len(items)} episodes, {res['_pairs']} pairs, demonstrated change "
                  f"{res['_rms_target_rad']:.4f} rad RMS; {cols}; mean |pixel change| between the two episodes' "
                  f"frames (0-1): {change}", flush=True)  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(sys.argv[1:])
