"""FiLM (Perez et al. 2018): a conditioning vector scales and shifts every channel of a feature map."""

from __future__ import annotations

import torch
from torch import nn


class FiLM(nn.Module):
    """x * (1 + gamma(c)) + beta(c), per channel. The generator starts at zero, so an untrained FiLM is
    the identity and a pretrained backbone is not disturbed at the start of training (RT-1's choice)."""

    def __init__(self, cond_dim: int, channels: int):
        super().__init__()
        self.proj = nn.Linear(cond_dim, 2 * channels)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if cond.shape[0] != x.shape[0]:
            raise ValueError(f"FiLM: {cond.shape[0]} conditioning vectors for a batch of {x.shape[0]} feature maps")
        gamma, beta = self.proj(cond).chunk(2, dim=-1)
        return x * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
