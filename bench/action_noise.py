"""How much of each leader channel (the low level's action targets) is step-to-step noise, over DABI episodes.

    .venv/bin/python bench/action_noise.py PROCESSED_DIR [N_EPISODES]

PROCESSED_DIR: a pipeline's `data/processed/<task>` (its `dabi/*.parquet`; one DABI copy an episode is read).
Prints per quantity and joint the channel's spread (std over all samples, what z-scoring divides by) and the
spread of its sample-to-sample change over sqrt(2) (for white noise on a smooth signal, the noise's std) as a
fraction of it. The low level z-scores every channel alone, so a channel whose fraction is large keeps an L1
floor of about that size in normalised units however well the model learns the rest.
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(argv: list[str]) -> None:
    import numpy as np
    import polars as pl

    from bihil.data.layout import JOINT_QUANTITIES, LEADER, joint_column

    processed, *rest = argv
    files = sorted((Path(processed) / "dabi").glob("*.parquet"))
    if not files:
        sys.exit(f"action_noise: no dabi/*.parquet under {processed} (run the augment stage first)")
    files = files[: int(rest[0])] if rest else files
    per_q: dict[str, list[np.ndarray]] = {q: [] for q in JOINT_QUANTITIES}
    for f in files:
        df = pl.read_parquet(f)
        df = df.filter(pl.col("copy_id") == df["copy_id"].min())  # the copies share the signal
        for q in JOINT_QUANTITIES:
            col = joint_column(LEADER, q)
            if col not in df.columns:
                sys.exit(f"action_noise: {f} has no column {col} (a bimanual task's leader columns are per arm)")
            per_q[q].append(np.asarray(df[col].to_list(), dtype=float))
    print(f"{len(files)} episodes (one DABI copy each): quantity, per joint: std | step noise / std")
    for q, eps in per_q.items():
        std = np.concatenate(eps).std(0)
        noise = np.concatenate([np.diff(e, axis=0) for e in eps]).std(0) / np.sqrt(2.0)
        ratio = noise / np.maximum(std, 1e-12)
        print(f"  {q}: " + "  ".join(f"{s:.4g} | {r:.3f}" for s, r in zip(std, ratio, strict=True)))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
