"""Spatial-softmax keypoints (Levine et al. 2016; robomimic's image encoders): where in a feature map each of K
learned detectors fires, as an expected (x, y) in [-1, 1].

A token grid of a few cells a camera (3x4 at the quick profile's sizes) says *what* is in view but hardly
*where* to within a cell; a keypoint's expectation over a finer map is a coordinate a linear layer can turn
into a correction of the arm's target."""

from __future__ import annotations

import torch
from torch import nn

KEYPOINT_DIMS = 2  # (x, y)


class SpatialSoftmax(nn.Module):
    """(N, C, H, W) features -> (N, K, 2) expected pixel coordinates of K 1x1-conv detectors, x and y in [-1, 1]
    (the map's left / top edge is -1), under a softmax over the map with a learned temperature."""

    def __init__(self, channels: int, keypoints: int):
        super().__init__()
        if keypoints < 1:
            raise ValueError(f"spatial softmax: keypoints={keypoints}, expected >= 1")
        self.detect = nn.Conv2d(channels, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.keypoints = keypoints

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        logits = self.detect(x).flatten(2) / self.log_temperature.exp()  # (N, K, H*W)
        weights = logits.softmax(dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(h * w, KEYPOINT_DIMS)
        return weights @ grid  # (N, K, 2)
