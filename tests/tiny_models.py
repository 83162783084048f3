"""Tiny, untrained policies for tests of the closed loop (evaluation, aggregation)."""

from __future__ import annotations

import numpy as np
import torch


def start_pose(cfg) -> np.ndarray:
    """Every arm pair's start joints, in the world's pair order (the low level's state / action layout)."""
    from bihil.sim.episode import SimWorld

    world = SimWorld(cfg, cfg["task"]["configurations"][0], 0, render=False)
    return np.concatenate([p.q_home for p in world.pairs.values()])


def tiny_low_policy(cfg, variant, instruction_dim=8, action_std=1e-4, seed=0):
    """An untrained low-level policy of `variant` whose actions are the start pose (every pair's joints)
    plus the network's output times `action_std`: at the default tiny std an untrained network commands
    "stay home"; a larger one gives actions that depend on the images and the state."""
    from bihil.policy.low_level import QUANTITIES_FORCE, QUANTITIES_NO_FORCE, LowLevelPolicy, NormStats, PolicySpec

    low = dict(cfg["low"], variant=variant)
    force = variant != "bi_act_no_force"
    q = list(QUANTITIES_FORCE if force else QUANTITIES_NO_FORCE)
    dim = instruction_dim if variant in ("bihil", "command_only") else 0
    cam = cfg["sim"]["camera"]
    home = start_pose(cfg)
    spec = PolicySpec(list(cfg["task"]["cameras"]), len(home), dim, int(cam["height"]), int(cam["width"]), q)
    torch.manual_seed(seed)
    policy = LowLevelPolicy(low, spec)
    a_mean = torch.tensor(np.concatenate([home] + [np.zeros(len(home))] * (len(q) - 1)), dtype=torch.float32)
    n = spec.state_dim
    policy.set_normalization(NormStats(torch.zeros(n), torch.ones(n), a_mean, torch.full((n,), float(action_std))))
    return policy.eval()
