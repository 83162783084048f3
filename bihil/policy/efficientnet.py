"""EfficientNet (B0 by default) with FiLM after every MBConv block, written here so that parameter names
match torchvision's `efficientnet_b0().state_dict()` (torchvision is not a dependency).

ImageNet weights: save `torchvision.models.efficientnet_b0(weights="IMAGENET1K_V1").state_dict()` with
`torch.save` on any machine that has torchvision, and give the file as `low.backbone_weights`. The FiLM
generators are separate modules (`FilmEfficientNet.film`), zero-initialised so a pretrained backbone
starts out unmodulated (as RT-1's FiLM-EfficientNet does). Width / depth multipliers other than 1 make a
smaller network (the quick profile on CPU) that no torchvision checkpoint fits."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from bihil.policy.film import FiLM

# torchvision's MBConvConfig table for B0: (expand_ratio, kernel, stride, in_channels, out_channels, layers)
B0_STAGES: tuple[tuple[int, int, int, int, int, int], ...] = (
    (1, 3, 1, 32, 16, 1),
    (6, 3, 2, 16, 24, 2),
    (6, 5, 2, 24, 40, 2),
    (6, 3, 2, 40, 80, 3),
    (6, 5, 1, 80, 112, 3),
    (6, 5, 2, 112, 192, 4),
    (6, 3, 1, 192, 320, 1),
)
RGB = 3
STEM_WEIGHT = "features.0.0.weight"
COORD_CHANNELS = 2  # x, y
HEAD_EXPANSION = 4  # torchvision: the head conv has 4x the last stage's channels (1280 for B0)
SE_REDUCTION = 4  # squeeze channels = block input channels // 4 (torchvision MBConv)
CHANNEL_DIVISOR = 8  # torchvision's _make_divisible
IMAGENET_CLASSES = 1000
# What ImageNet-trained weights expect of their input (torchvision's transforms for efficientnet_b0).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def make_divisible(v: float, divisor: int = CHANNEL_DIVISOR) -> int:
    """torchvision's rounding of scaled channel counts (never more than 10% below v)."""
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


class ConvNormAct(nn.Sequential):
    """torchvision's Conv2dNormActivation: keys `.0` (conv, no bias) and `.1` (batch norm)."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, groups: int = 1, act: bool = True):
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cout, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
        ]
        if act:
            layers.append(nn.SiLU(inplace=True))
        super().__init__(*layers)


class SqueezeExcitation(nn.Module):
    """torchvision's SqueezeExcitation: `fc1`, `fc2` are 1x1 convs with bias."""

    def __init__(self, channels: int, squeeze: int):
        super().__init__()
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc1 = nn.Conv2d(channels, squeeze, 1)
        self.fc2 = nn.Conv2d(squeeze, channels, 1)
        self.activation = nn.SiLU(inplace=True)
        self.scale_activation = nn.Sigmoid()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.fc2(self.activation(self.fc1(self.avgpool(x))))
        return x * self.scale_activation(s)


class StochasticDepth(nn.Module):
    """Row-wise drop path (torchvision.ops.StochasticDepth, mode="row"); identity in eval mode."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = torch.empty((x.shape[0],) + (1,) * (x.ndim - 1), dtype=x.dtype, device=x.device)
        return x * mask.bernoulli_(keep).div_(keep)


class MBConv(nn.Module):
    """torchvision's MBConv: `block` = [expand] + depthwise + SE + project, residual when shapes allow."""

    def __init__(self, expand: int, kernel: int, stride: int, cin: int, cout: int, sd_prob: float):
        super().__init__()
        self.use_res_connect = stride == 1 and cin == cout
        mid = make_divisible(cin * expand)
        layers: list[nn.Module] = []
        if mid != cin:
            layers.append(ConvNormAct(cin, mid, 1))
        layers.append(ConvNormAct(mid, mid, kernel, stride, groups=mid))
        layers.append(SqueezeExcitation(mid, max(1, cin // SE_REDUCTION)))
        layers.append(ConvNormAct(mid, cout, 1, act=False))
        self.block = nn.Sequential(*layers)
        self.stochastic_depth = StochasticDepth(sd_prob)
        self.out_channels = cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        if self.use_res_connect:
            y = self.stochastic_depth(y) + x
        return y


OUTPUT_STRIDES = (16, 32)
LAST_DOWNSAMPLING_STAGE = 5  # 112 -> 192 channels, stride 2 (torchvision's features.6)


@dataclass(frozen=True)
class BackboneSpec:
    width_mult: float = 1.0
    depth_mult: float = 1.0
    stochastic_depth: float = 0.2  # torchvision's B0 value, scaled linearly over the blocks
    with_head: bool = True  # the 1x1 conv to 1280 (x width) channels, features.8
    # 32: torchvision's B0. 16: the last downsampling stage (features.6) keeps its input's size, so a small
    # image gives a finer feature map (48x64: 3x4 tokens instead of 2x2); every parameter keeps its shape.
    output_stride: int = 32
    # > 1: the image is folded space-to-depth by this factor before the stem (pixel_unshuffle: 2 -> each 2x2
    # block of pixels becomes 12 channels), so the stem sees every pixel of an image twice the size at the
    # cost of one half the size. Only the stem's weight changes shape (3 * factor^2 input channels);
    # `load_backbone_weights` spreads torchvision's stem over the block (the same as area-averaging first).
    space_to_depth: int = 1
    # True: two channels more at the stem's input, each pixel's x and y in [-1, 1] over the (folded) image
    # (CoordConv, Liu et al. 2018), so a feature can say where in its cell an object is, not only that it is in
    # it. Only the stem's weight changes shape; `load_backbone_weights` gives the two channels zero weight.
    coord_channels: bool = False

    def __post_init__(self) -> None:
        if self.output_stride not in OUTPUT_STRIDES:
            raise ValueError(f"backbone output_stride {self.output_stride}: expected one of {OUTPUT_STRIDES}")
        if self.space_to_depth < 1:
            raise ValueError(f"backbone space_to_depth {self.space_to_depth}: expected >= 1")

    @property
    def in_channels(self) -> int:
        return RGB * self.space_to_depth**2 + (COORD_CHANNELS if self.coord_channels else 0)

    def stage_strides(self) -> list[int]:
        """Stride of each MBConv stage's first block, B0_STAGES order."""
        strides = [s for _, _, s, *_ in B0_STAGES]
        if self.output_stride == 16:
            strides[LAST_DOWNSAMPLING_STAGE] = 1
        return strides


class EfficientNet(nn.Module):
    """`features` exactly as torchvision's EfficientNet; `classifier` only when asked (weights loading)."""

    def __init__(self, spec: BackboneSpec = BackboneSpec(), classifier: bool = False):
        super().__init__()
        stages = [
            (e, k, s, make_divisible(ci * spec.width_mult), make_divisible(co * spec.width_mult),
             int(math.ceil(n * spec.depth_mult)))
            for (e, k, _, ci, co, n), s in zip(B0_STAGES, spec.stage_strides(), strict=True)
        ]  # fmt: skip
        total = sum(s[-1] for s in stages)
        self.space_to_depth = spec.space_to_depth
        self.coord_channels = spec.coord_channels
        layers: list[nn.Module] = [ConvNormAct(spec.in_channels, stages[0][3], 3, stride=2)]
        block_id = 0
        self.block_channels: list[int] = []
        self.stage_channels = [s[4] for s in stages]
        for expand, kernel, stride, cin, cout, n in stages:
            stage: list[nn.Module] = []
            for i in range(n):
                sd = spec.stochastic_depth * block_id / total
                stage.append(MBConv(expand, kernel, stride if i == 0 else 1, cin if i == 0 else cout, cout, sd))
                self.block_channels.append(cout)
                block_id += 1
            layers.append(nn.Sequential(*stage))
        last = stages[-1][4]
        self.out_channels = last
        if spec.with_head:
            self.out_channels = HEAD_EXPANSION * last  # torchvision: last_channel=None -> 4x (1280 for B0)
            layers.append(ConvNormAct(last, self.out_channels, 1))
        self.features = nn.Sequential(*layers)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        if classifier:
            self.classifier = nn.Sequential(nn.Dropout(0.2), nn.Linear(self.out_channels, IMAGENET_CLASSES))

    def blocks(self) -> list[MBConv]:
        return [m for stage in self.features[1 : 1 + len(B0_STAGES)] for m in stage]  # type: ignore[union-attr]

    def fold(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> the stem's input: space-to-depth when asked (H, W multiples of the factor), then the
        coordinate channels when asked."""
        s = self.space_to_depth
        if s > 1:
            if x.shape[-2] % s or x.shape[-1] % s:
                raise ValueError(f"backbone space_to_depth {s}: image {tuple(x.shape[-2:])} is not a multiple of it")
            x = F.pixel_unshuffle(x, s)
        return with_coordinates(x) if self.coord_channels else x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.features(self.fold(x))
        if hasattr(self, "classifier"):
            return self.classifier(torch.flatten(self.avgpool(x), 1))
        return x


def with_coordinates(x: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) -> (N, C + 2, H, W): channel C is each pixel's x, C + 1 its y, both -1 ... 1 edge to edge."""
    n, _, h, w = x.shape
    ys = torch.linspace(-1.0, 1.0, h, dtype=x.dtype, device=x.device).view(1, 1, h, 1).expand(n, 1, h, w)
    xs = torch.linspace(-1.0, 1.0, w, dtype=x.dtype, device=x.device).view(1, 1, 1, w).expand(n, 1, h, w)
    return torch.cat([x, xs, ys], dim=1)


class FilmEfficientNet(nn.Module):
    """EfficientNet features with FiLM(cond) applied after every MBConv block; `cond=None` or
    `film_dim=0`: no modulation (the Bi-ACT baselines have no instruction)."""

    def __init__(self, spec: BackboneSpec, film_dim: int = 0):
        super().__init__()
        self.backbone = EfficientNet(spec)
        self.film = nn.ModuleList(FiLM(film_dim, c) for c in self.backbone.block_channels) if film_dim else None
        self.out_channels = self.backbone.out_channels

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """The feature map."""
        return self.tapped(x, cond, None)[0]

    def tapped(
        self, x: torch.Tensor, cond: torch.Tensor | None, tap: int | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The feature map and, with `tap` (an MBConv stage index), that stage's (modulated) output; None without."""
        if tap is not None and not 0 <= tap < len(B0_STAGES):
            raise ValueError(f"backbone: no MBConv stage {tap} to tap (it has {len(B0_STAGES)})")
        f = self.backbone.features
        x = f[0](self.backbone.fold(x))
        k, tapped = 0, None
        for i, stage in enumerate(f[1 : 1 + len(B0_STAGES)]):
            for block in stage:
                x = block(x)
                if self.film is not None and cond is not None:
                    x = self.film[k](x, cond)
                k += 1
            if i == tap:
                tapped = x
        for layer in f[1 + len(B0_STAGES) :]:
            x = layer(x)
        return x, tapped


def load_backbone_weights(backbone: EfficientNet, path: str | Path) -> list[str]:
    """Load a torchvision efficientnet_b0 state_dict file into `backbone`; the classifier is dropped.
    Returns the ignored keys. A missing file or mismatched shapes is an error naming the file."""
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: no EfficientNet weights here (low.backbone_weights). Save torchvision's "
            "efficientnet_b0(weights='IMAGENET1K_V1').state_dict() there, or set it empty for random init."
        )
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    ignored = [k for k in state if not k.startswith("features.")]
    own = backbone.state_dict()
    feats = {k: v for k, v in state.items() if k.startswith("features.")}
    s = backbone.space_to_depth
    if s > 1 and STEM_WEIGHT in feats and feats[STEM_WEIGHT].shape[1] == RGB:
        # pixel_unshuffle puts colour c's 2x2 block at channels c*s^2 ... c*s^2 + s^2 - 1: the same weight on
        # each, over s^2, is the torchvision stem on the area-averaged image.
        feats[STEM_WEIGHT] = feats[STEM_WEIGHT].repeat_interleave(s * s, dim=1) / (s * s)
    if backbone.coord_channels and STEM_WEIGHT in feats and feats[STEM_WEIGHT].shape[1] == RGB * s * s:
        # The coordinates get zero weight: the loaded network computes what it computed without them.
        w = feats[STEM_WEIGHT]
        feats[STEM_WEIGHT] = torch.cat([w, w.new_zeros(w.shape[0], COORD_CHANNELS, *w.shape[2:])], dim=1)
    bad = [
        f"{k}: {tuple(v.shape)} vs {tuple(own[k].shape)}"
        for k, v in feats.items()
        if k in own and v.shape != own[k].shape
    ]
    missing = sorted(set(own) - set(feats))
    unexpected = sorted(set(feats) - set(own))
    if bad or missing or unexpected:
        raise ValueError(
            f"{path}: not an efficientnet_b0 state_dict for this backbone (width/depth multipliers must be "
            f"1): shape mismatches {bad[:3]}, missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    backbone.load_state_dict(feats, strict=False)
    return ignored


def stage_output_strides(spec: BackboneSpec) -> list[int]:
    """Each MBConv stage's output stride over the folded image (the stem halves it first)."""
    out, stride = [], 2
    for s in spec.stage_strides():
        stride *= s
        out.append(stride)
    return out


def feature_hw(height: int, width: int, spec: BackboneSpec) -> tuple[int, int]:
    """Spatial size of the feature map: the space-to-depth fold, then the stem and the stride-2 stages, each
    ceil(x / 2) ('same' padding)."""
    strides = [2, *spec.stage_strides()]
    h, w = height // spec.space_to_depth, width // spec.space_to_depth
    for s in strides:
        h, w = (h - 1) // s + 1, (w - 1) // s + 1
    return h, w


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """In place, for inference: every ConvNormAct's batch norm folded into its conv (one op instead of
    two per layer; the keys change, so do it on a copy that is not saved). Eval-mode statistics only."""
    for m in module.modules():
        if isinstance(m, ConvNormAct) and isinstance(m[1], nn.BatchNorm2d):
            conv, bn = m[0], m[1]
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            fused = nn.Conv2d(
                conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                groups=conv.groups, bias=True,
            ).to(conv.weight)  # fmt: skip
            with torch.no_grad():
                fused.weight.copy_(conv.weight * scale[:, None, None, None])
                fused.bias.copy_(bn.bias - bn.running_mean * scale)
            m[0], m[1] = fused, nn.Identity()
    return module
