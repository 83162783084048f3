"""Random-shift image augmentation (DrQ, Kostrikov et al. 2020; robomimic's crop randomisation): each image
padded by `pad` pixels (edge pixels repeated) and cut back to its size at a random offset, so every image of a
batch moves by up to `pad` pixels in x and y on its own.

The low level learns a grasp from a few demonstrations whose frames barely differ; a shifted copy keeps where
the gripper stands against the object (what a grasp needs) and moves where both stand in the frame (what a
small data set lets the model memorise instead)."""

from __future__ import annotations

import torch
from torch.nn import functional as F


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """(N, C, H, W) float -> the same shape, each image shifted by a uniform integer in [-pad, pad] in x and y."""
    if pad < 0:
        raise ValueError(f"random_shift: pad {pad} must be >= 0")
    if pad == 0:
        return images
    n, c, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    dev = images.device
    oy = torch.randint(0, 2 * pad + 1, (n,), device=dev, generator=generator)
    ox = torch.randint(0, 2 * pad + 1, (n,), device=dev, generator=generator)
    rows = (oy[:, None] + torch.arange(h, device=dev))[:, None, :, None]  # (N, 1, H, 1)
    cols = (ox[:, None] + torch.arange(w, device=dev))[:, None, None, :]  # (N, 1, 1, W)
    batch = torch.arange(n, device=dev)[:, None, None, None]
    chan = torch.arange(c, device=dev)[None, :, None, None]
    return padded[batch, chan, rows, cols]
