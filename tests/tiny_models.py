"""Tiny, untrained policies for tests of the closed loop (evaluation, aggregation)."""

from __future__ import annotations

import numpy as np
import torch


def tiny_low_policy(cfg, variant, instruction_dim=8):
    """An untrained low-level policy of `variant` whose actions are pinned to the start pose."""
    from bihil.policy.low_level import QUANTITIES_FORCE, QUANTITIES_NO_FORCE, LowLevelPolicy, NormStats, PolicySpec
    from bihil.sim.episode import SimWorld

    low = dict(cfg["low"], variant=variant)
    force = variant != "bi_act_no_force"
    q = list(QUANTITIES_FORCE if force else QUANTITIES_NO_FORCE)
    dim = instruction_dim if variant in ("bihil", "command_only") else 0
    cam = cfg["sim"]["camera"]
    spec = PolicySpec(list(cfg["task"]["cameras"]), 5, dim, int(cam["height"]), int(cam["width"]), q)
    torch.manual_seed(0)
    policy = LowLevelPolicy(low, spec)
    # Actions pinned to the start pose (tiny std): an untrained network then commands "stay home".
    home = SimWorld(cfg, "left", 0, render=False).q_home
    a_mean = torch.tensor(np.concatenate([home] + [np.zeros(5)] * (len(q) - 1)), dtype=torch.float32)
    n = spec.state_dim
    policy.set_normalization(NormStats(torch.zeros(n), torch.ones(n), a_mean, torch.full((n,), 1e-4)))
    return policy.eval()
