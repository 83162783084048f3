"""The low-level force-aware policy: an ACT-style transformer CVAE written here.

    images of every camera --FiLM-EfficientNet(instruction)--> feature tokens ┐
    follower (angle, velocity[, torque]) -> state token                      ├─ encoder ─ decoder(chunk
    z (CVAE latent; 0 at run time), instruction token, SPR-level token      ┘            queries) -> head
    -> chunk of future leader (angle, velocity[, torque]), normalised

Training: a CVAE encoder reads [CLS, state, target chunk] for q(z | chunk); L = L1 + beta KL(q || N(0, I)).
Variants (one implementation): which conditioning tokens exist and whether torque is in the state and the
action. Normalisation statistics (from the training split) are buffers, so they travel in the state_dict.
Every decoder layer's output feeds the next and only the last layer's feeds the head (ACT's code kept
the first layer's output of seven, so six were dead weight)."""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from torch import nn
from torch.nn import functional as F

from bihil.atomic import atomic_path
from bihil.config.low import LowLevelConfig
from bihil.policy.efficientnet import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    BackboneSpec,
    FilmEfficientNet,
    feature_hw,
    load_backbone_weights,
    stage_output_strides,
)
from bihil.policy.image_shift import random_shift
from bihil.policy.keypoints import KEYPOINT_DIMS, SpatialSoftmax
from bihil.variants import LOW_VARIANTS, LowVariant, get_low_variant

POLICY_FORMAT = 2  # bump when the saved policy file's layout changes
QUANTITIES_FORCE = ("position", "velocity", "effort")
QUANTITIES_NO_FORCE = ("position", "velocity")
EMBED_INIT_STD = 0.02  # learned positional / query embeddings start small (BERT's and ViT's scale)


# The low-level variants are the registry's (bihil/variants.py): which inputs the low level reads.
Variant = LowVariant
VARIANTS = LOW_VARIANTS
get_variant = get_low_variant


def low_config(cfg: LowLevelConfig | Mapping[str, Any]) -> LowLevelConfig:
    """The `low` section as a typed object (from the composed config's plain dict, schema-checked)."""
    if isinstance(cfg, LowLevelConfig):
        return cfg
    data = dict(cfg)
    if isinstance(data.get("n_spr_levels"), str):  # an unresolved interpolation outside a full config
        raise ValueError("low.n_spr_levels: pass the resolved `low` section (bihil.config.to_dict)")
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(LowLevelConfig), data))  # type: ignore[return-value]


@dataclass
class PolicySpec:
    """What the data fixes about the model: stored with it, checked at run time."""

    cameras: list[str]
    n_joints: int
    instruction_dim: int  # 0 for variants without an instruction
    camera_height: int  # the images the policy is given (resized inside to the config's size)
    camera_width: int
    quantities: list[str] = field(default_factory=lambda: list(QUANTITIES_FORCE))

    @property
    def state_dim(self) -> int:
        return self.n_joints * len(self.quantities)

    @property
    def action_dim(self) -> int:
        return self.state_dim


@dataclass
class NormStats:
    state_mean: torch.Tensor
    state_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor


@dataclass
class LowLevelOutput:
    actions: torch.Tensor  # (B, chunk, A) normalised prediction
    mu: torch.Tensor | None = None  # (B, latent) posterior, training only
    logvar: torch.Tensor | None = None
    target: torch.Tensor | None = None  # (B, chunk, A) normalised target, when one was given


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over latent dims, mean over the batch (ACT)."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()


def masked_l1(
    pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor | None, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean |pred - target| over the chunk steps that exist (padding past an episode's end excluded); with
    `weights` (A,), each channel's error times its weight (a mean weight of 1 keeps the scale)."""
    err = (pred - target).abs()
    if weights is not None:
        err = err * weights
    if is_pad is None:
        return err.mean()
    valid = (~is_pad).unsqueeze(-1).to(err.dtype)
    return (err * valid).sum() / (valid.sum() * err.shape[-1]).clamp_min(1.0)


def cvae_loss(
    out: LowLevelOutput, is_pad: torch.Tensor | None, beta: float, weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict]:
    """L1 (channels weighted by `weights`, the model's `loss_weight`, where given) + beta KL; the parts as logged."""
    if out.target is None or out.mu is None or out.logvar is None:
        raise ValueError("cvae_loss: the model was called without a target chunk")
    l1 = masked_l1(out.actions, out.target, is_pad, weights)
    kl = kl_divergence(out.mu, out.logvar)
    return l1 + beta * kl, {"l1": l1.detach(), "kl": kl.detach()}


def channel_loss_weights(cfg: LowLevelConfig, spec: PolicySpec) -> torch.Tensor:
    """(A,) the L1 weight of every action channel from `low.loss_weights`, scaled to a mean of 1."""
    per = asdict(cfg.loss_weights)
    w = torch.tensor([float(per[q]) for q in spec.quantities for _ in range(spec.n_joints)])
    if not w.sum() > 0:
        raise ValueError(f"low.loss_weights {per}: every channel of {list(spec.quantities)} has weight 0")
    return w / w.mean()


def _encoder(cfg: LowLevelConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        cfg.hidden_dim,
        cfg.n_heads,
        cfg.ff_dim,
        cfg.dropout,
        cfg.activation,
        batch_first=True,
        norm_first=cfg.pre_norm,
    )
    norm = nn.LayerNorm(cfg.hidden_dim) if cfg.pre_norm else None
    return nn.TransformerEncoder(layer, layers, norm=norm, enable_nested_tensor=False)


class LowLevelPolicy(nn.Module):
    def __init__(self, cfg: LowLevelConfig | Mapping[str, Any], spec: PolicySpec):
        super().__init__()
        cfg = low_config(cfg)
        self.cfg, self.spec = cfg, spec
        self.variant = get_variant(cfg.variant)
        expected = list(QUANTITIES_FORCE if self.variant.force else QUANTITIES_NO_FORCE)
        if list(spec.quantities) != expected:
            raise ValueError(f"low.variant {cfg.variant}: state quantities must be {expected}, got {spec.quantities}")
        if self.variant.instruction and spec.instruction_dim <= 0:
            raise ValueError(f"low.variant {cfg.variant} needs instruction embeddings (instruction_dim > 0)")
        if cfg.hidden_dim % cfg.n_heads:
            raise ValueError(f"low: hidden_dim {cfg.hidden_dim} is not divisible by n_heads {cfg.n_heads}")
        if not 0 <= cfg.spr_jitter_levels < cfg.n_spr_levels:
            raise ValueError(f"low.spr_jitter_levels {cfg.spr_jitter_levels}: must be in [0, {cfg.n_spr_levels})")
        if cfg.image_shift_px < 0:
            raise ValueError(f"low.image_shift_px={cfg.image_shift_px}: expected >= 0 (0: no shift)")
        d, s_dim, a_dim = cfg.hidden_dim, spec.state_dim, spec.action_dim
        self.image_hw = (cfg.image_height or spec.camera_height, cfg.image_width or spec.camera_width)

        bspec = BackboneSpec(
            cfg.backbone_width_mult, cfg.backbone_depth_mult, cfg.backbone_stochastic_depth,
            output_stride=cfg.backbone_output_stride, space_to_depth=cfg.backbone_space_to_depth,
            coord_channels=cfg.backbone_coord_channels,
        )  # fmt: skip
        film_dim = spec.instruction_dim if (self.variant.instruction and cfg.film) else 0
        self.backbone = FilmEfficientNet(bspec, film_dim)
        if cfg.backbone_weights:
            load_backbone_weights(self.backbone.backbone, cfg.backbone_weights)
        self.input_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        fh, fw = feature_hw(*self.image_hw, bspec)
        self.keypoint_stage: int | None = None
        if cfg.keypoints < 0:
            raise ValueError(f"low.keypoints={cfg.keypoints}: expected >= 0 (0: no keypoint token)")
        if cfg.keypoints:
            strides = stage_output_strides(bspec)
            if cfg.keypoint_stride not in strides:
                raise ValueError(
                    f"low.keypoint_stride={cfg.keypoint_stride}: the backbone's stages end at strides "
                    f"{sorted(set(strides))}"
                )
            self.keypoint_stage = max(i for i, s in enumerate(strides) if s == cfg.keypoint_stride)
            self.keypoints = SpatialSoftmax(self.backbone.backbone.stage_channels[self.keypoint_stage], cfg.keypoints)
            self.keypoint_proj = nn.Linear(KEYPOINT_DIMS * cfg.keypoints, d)
        self.n_image_tokens = len(spec.cameras) * (fh * fw + int(cfg.keypoints > 0))
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

        # Conditioning tokens: latent, state, [instruction], [SPR level].
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        self.state_proj = nn.Linear(s_dim, d)
        self.instr_proj = nn.Linear(spec.instruction_dim, d) if self.variant.instruction else None
        self.spr_embed = nn.Embedding(cfg.n_spr_levels, d) if self.variant.spr else None
        n_cond = 2 + int(self.variant.instruction) + int(self.variant.spr)
        self.pos_embed = nn.Parameter(torch.randn(1, n_cond + self.n_image_tokens, d) * EMBED_INIT_STD)
        self.encoder = _encoder(cfg, cfg.enc_layers)
        dec_layer = nn.TransformerDecoderLayer(
            d, cfg.n_heads, cfg.ff_dim, cfg.dropout, cfg.activation, batch_first=True, norm_first=cfg.pre_norm
        )
        self.decoder = nn.TransformerDecoder(dec_layer, cfg.dec_layers, norm=nn.LayerNorm(d))
        self.query_embed = nn.Parameter(torch.randn(1, cfg.chunk_size, d) * EMBED_INIT_STD)
        self.action_head = nn.Linear(d, a_dim)
        self.state_skip = nn.Parameter(torch.zeros(cfg.chunk_size, a_dim, s_dim)) if cfg.state_skip else None

        # CVAE (style) encoder over [CLS, state, target chunk].
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.cvae_state_proj = nn.Linear(s_dim, d)
        self.cvae_action_proj = nn.Linear(a_dim, d)
        self.cvae_pos = nn.Parameter(torch.randn(1, 2 + cfg.chunk_size, d) * EMBED_INIT_STD)
        self.cvae_encoder = _encoder(cfg, cfg.cvae_enc_layers)
        self.latent_head = nn.Linear(d, 2 * cfg.latent_dim)

        # Not saved with the weights: a training choice, read from the config (a policy file predates it).
        self.register_buffer("loss_weight", channel_loss_weights(cfg, spec), persistent=False)
        self.register_buffer("state_mean", torch.zeros(s_dim))
        self.register_buffer("state_std", torch.ones(s_dim))
        self.register_buffer("action_mean", torch.zeros(a_dim))
        self.register_buffer("action_std", torch.ones(a_dim))

    # --- normalisation ---

    def set_normalization(self, stats: NormStats) -> None:
        for name in ("state_mean", "state_std", "action_mean", "action_std"):
            value = getattr(stats, name).to(getattr(self, name))
            if value.shape != getattr(self, name).shape or not torch.isfinite(value).all():
                raise ValueError(f"normalisation {name}: shape {tuple(value.shape)} or non-finite values")
            getattr(self, name).copy_(value)

    def action_reference(self, state: torch.Tensor) -> torch.Tensor | None:
        """(B, S) raw state -> (B, 1, A): what the model's actions are offsets from (the follower's angle in
        the angle channels, zero elsewhere), or None for absolute actions. State and action share layout."""
        if not self.cfg.relative_position:
            return None
        j = self.spec.n_joints
        ref = state.new_zeros(state.shape[0], 1, self.spec.action_dim)
        ref[:, 0, :j] = state[:, :j]
        return ref

    def normalize_actions(self, a: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Raw leader chunk (B, T, A) -> the model's normalised targets, given the raw state it follows."""
        ref = self.action_reference(state)
        return ((a - ref if ref is not None else a) - self.action_mean) / self.action_std

    def denormalize_actions(self, a: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The model's normalised output -> raw leader chunk (absolute angles)."""
        out = a * self.action_std + self.action_mean
        ref = self.action_reference(state)
        return out + ref if ref is not None else out

    # --- forward ---

    def image_tokens(self, images: torch.Tensor, instruction: torch.Tensor | None) -> torch.Tensor:
        """(B, C, 3, H, W) uint8 (or float in [0, 1]) -> (B, C * h * w, hidden)."""
        b, c = images.shape[:2]
        if c != len(self.spec.cameras):
            raise ValueError(f"low-level policy: {c} camera images, the model has {len(self.spec.cameras)}")
        x = images.flatten(0, 1)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        if tuple(x.shape[-2:]) != self.image_hw:
            # Area averaging: alias-free when shrinking and ~10x cheaper than antialiased bilinear at batch 1.
            x = F.interpolate(x, size=self.image_hw, mode="area")
        if self.training and self.cfg.image_shift_px > 0:
            x = random_shift(x, self.cfg.image_shift_px)
        x = (x - self.pixel_mean) / self.pixel_std
        cond = instruction.repeat_interleave(c, dim=0) if instruction is not None else None
        out, tapped = self.backbone.tapped(x, cond, self.keypoint_stage)
        tokens = self.input_proj(out).flatten(2).transpose(1, 2)  # (B*C, h*w, d)
        if tapped is not None:  # one keypoint token a camera
            tokens = torch.cat([tokens, self.keypoint_proj(self.keypoints(tapped).flatten(1))[:, None]], dim=1)
        return tokens.reshape(b, -1, tokens.shape[-1])

    def forward(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        instruction: torch.Tensor | None = None,
        spr_level: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        is_pad: torch.Tensor | None = None,
    ) -> LowLevelOutput:
        """Raw (unnormalised) state and target chunk in, normalised chunk out. Without `actions`, z = 0
        (the prior mean: what the robot runs)."""
        if self.variant.instruction and instruction is None:
            raise ValueError(f"low.variant {self.cfg.variant}: needs the instruction embedding")
        if self.variant.spr and spr_level is None:
            raise ValueError(f"low.variant {self.cfg.variant}: needs the SPR level")
        b = state.shape[0]
        state_n = (state - self.state_mean) / self.state_std
        if self.training and self.cfg.state_noise_std > 0:
            state_n = state_n + torch.randn_like(state_n) * self.cfg.state_noise_std
        mu = logvar = target = None
        if actions is not None:
            target = self.normalize_actions(actions, state)
            tokens = torch.cat(
                [
                    self.cls_token.expand(b, -1, -1),
                    self.cvae_state_proj(state_n)[:, None],
                    self.cvae_action_proj(target),
                ],
                dim=1,
            )
            mask = None
            if is_pad is not None:  # CLS and state are never padding
                mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=is_pad.device), is_pad], dim=1)
            h = self.cvae_encoder(tokens + self.cvae_pos, src_key_padding_mask=mask)[:, 0]
            mu, logvar = self.latent_head(h).chunk(2, dim=-1)
            # Sampled in training; the posterior mean in eval, so validation does not consume the RNG.
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu
        else:
            z = state.new_zeros(b, self.cfg.latent_dim)

        cond = [self.latent_proj(z), self.state_proj(state_n)]
        instr = instruction if self.variant.instruction else None
        if self.instr_proj is not None:
            cond.append(self.instr_proj(instr))
        if self.spr_embed is not None:
            level = spr_level.long()
            k = self.cfg.spr_jitter_levels
            if self.training and k > 0:
                level = (level + torch.randint_like(level, -k, k + 1)).clamp(0, self.cfg.n_spr_levels - 1)
            cond.append(self.spr_embed(level))
        tokens = torch.cat([torch.stack(cond, dim=1), self.image_tokens(images, instr if self.cfg.film else None)], 1)
        memory = self.encoder(tokens + self.pos_embed)
        hs = self.decoder(self.query_embed.expand(b, -1, -1), memory)
        actions = self.action_head(hs)
        if self.state_skip is not None:
            actions = actions + torch.einsum("tas,bs->bta", self.state_skip, state_n)
        return LowLevelOutput(actions, mu, logvar, target)

    @torch.no_grad()
    def predict(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        instruction: torch.Tensor | None = None,
        spr_level: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, chunk, A) leader targets in physical units (z = 0)."""
        return self.denormalize_actions(self(images, state, instruction, spr_level).actions, state)


class LowLevelExport(nn.Module):
    """Inference as a fixed-signature module (the MLflow pt2 model): all four inputs always, unused ones
    ignored by variants that have no instruction / SPR."""

    def __init__(self, policy: LowLevelPolicy):
        super().__init__()
        self.policy = policy

    def forward(
        self, images: torch.Tensor, state: torch.Tensor, instruction: torch.Tensor, spr_level: torch.Tensor
    ) -> torch.Tensor:
        v = self.policy.variant
        out = self.policy(images, state, instruction if v.instruction else None, spr_level if v.spr else None)
        return self.policy.denormalize_actions(out.actions, state)


def example_inputs(policy: LowLevelPolicy, batch: int = 2) -> tuple[torch.Tensor, ...]:
    """Inputs of the right shapes (batch > 1 keeps the exported batch dimension dynamic)."""
    s = policy.spec
    return (
        torch.zeros(batch, len(s.cameras), 3, s.camera_height, s.camera_width, dtype=torch.uint8),
        torch.zeros(batch, s.state_dim),
        torch.zeros(batch, max(s.instruction_dim, 1)),
        torch.zeros(batch, dtype=torch.long),
    )


# --- saving a trained policy for the evaluator ---


def save_policy(path: str | Path, policy: LowLevelPolicy, extra: Mapping[str, Any] | None = None) -> Path:
    """One file with config, spec and weights (plain data: loads with weights_only=True)."""
    path = Path(path)
    state = {
        "format": POLICY_FORMAT,
        "config": asdict(policy.cfg),
        "spec": asdict(policy.spec),
        "state_dict": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
        "extra": dict(extra or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    return path


def load_policy(path: str | Path, map_location: str | torch.device = "cpu") -> LowLevelPolicy:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no low-level policy here (train it first: bihil.train.low_level)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        raise RuntimeError(f"{path}: not a readable policy file ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or state.get("format") != POLICY_FORMAT:
        raise RuntimeError(f"{path}: not a bihil low-level policy of format {POLICY_FORMAT}")
    cfg = dict(state["config"])
    cfg["backbone_weights"] = ""  # the weights are in the file; the original path need not exist here
    policy = LowLevelPolicy(cfg, PolicySpec(**state["spec"]))
    policy.load_state_dict(state["state_dict"])
    return policy.eval()


# --- running at 100 Hz ---


class LowLevelRunner:
    """The policy at control rate: one `step` per 100 Hz tick, a model query only when the chunker needs
    one. Give it what the robot has (per-camera RGB uint8 images in `spec.cameras` order, the follower's
    angle / velocity / torque, the current instruction embedding and SPR); it returns the leader targets
    for this tick. For `bi_act_no_force` there is no `effort` (the follower then runs by position).

    `members`: more trained policies of the same variant and data shapes (other training seeds): each query then
    asks every model and gives the mean of their leader targets (a run-time ensemble; each model denormalises its
    own chunk). The chunking follows `policy`."""

    def __init__(
        self,
        policy: LowLevelPolicy,
        execute_horizon: int | None = None,
        temporal_ensemble: bool | None = None,
        ensemble_k: float | None = None,
        device: str | torch.device = "cpu",
        fold_bn: bool = True,
        members: Sequence[LowLevelPolicy] = (),
    ):
        from bihil.policy.chunking import ActionChunker
        from bihil.policy.efficientnet import fold_batchnorm

        cfg = policy.cfg
        shape = (cfg.variant, cfg.chunk_size, asdict(policy.spec))
        for k, m in enumerate(members):
            if (m.cfg.variant, m.cfg.chunk_size, asdict(m.spec)) != shape:
                raise ValueError(
                    f"low-level runner: ensemble member {k} is {m.cfg.variant} (chunk {m.cfg.chunk_size}, {m.spec}); "
                    f"the first model is {cfg.variant} (chunk {cfg.chunk_size}, {policy.spec}): members must match it"
                )
        models = []
        for p in (policy, *members):
            model = copy.deepcopy(p).eval().to(device)
            if fold_bn:
                fold_batchnorm(model)  # a runtime copy: the saved policy keeps torchvision's keys
            models.append(model)
        self.policy, self.members, self.device = models[0], models[1:], torch.device(device)
        self.spec = policy.spec
        self.chunker = ActionChunker(
            cfg.chunk_size,
            self.spec.action_dim,
            cfg.execute_horizon if execute_horizon is None else execute_horizon,
            cfg.temporal_ensemble if temporal_ensemble is None else temporal_ensemble,
            cfg.ensemble_k if ensemble_k is None else ensemble_k,
        )

    def reset(self) -> None:
        self.chunker.reset()

    def _inputs(
        self,
        images: Any,
        follower: Mapping[str, Any],
        instruction: Any,
        spr: float | None,
    ) -> tuple[torch.Tensor, ...]:
        from bihil.data.labels import spr_bin

        spec, v = self.spec, self.policy.variant
        if isinstance(images, Mapping):
            images = [images[c] for c in spec.cameras]
        if len(images) != len(spec.cameras):
            raise ValueError(f"low-level runner: {len(images)} images for cameras {spec.cameras}")
        img = torch.from_numpy(np.stack([np.asarray(i, dtype=np.uint8) for i in images])).permute(0, 3, 1, 2)
        state = np.concatenate([np.asarray(follower[q], np.float32).reshape(-1) for q in spec.quantities])
        if state.shape != (spec.state_dim,):
            raise ValueError(f"low-level runner: follower state has {state.shape[0]} values, expected {spec.state_dim}")
        instr = torch.zeros(1, max(spec.instruction_dim, 1))
        if v.instruction:
            if instruction is None:
                raise ValueError(f"low-level runner: variant {self.policy.cfg.variant} needs the instruction embedding")
            instr = torch.from_numpy(np.array(instruction, np.float32)).reshape(1, -1)  # a copy: may be read-only
        level = torch.zeros(1, dtype=torch.long)
        if v.spr:
            if spr is None:
                raise ValueError(f"low-level runner: variant {self.policy.cfg.variant} needs the SPR")
            level = torch.as_tensor(spr_bin(np.array([spr]), self.policy.cfg.n_spr_levels).astype(np.int64))
        d = self.device
        return img[None].to(d), torch.from_numpy(state)[None].to(d), instr.to(d), level.to(d)

    def step(
        self,
        images: Any,
        follower: Mapping[str, Any],
        instruction: Any = None,
        spr: float | None = None,
    ) -> dict[str, np.ndarray]:
        return LowLevelRunner.step_batch([self], [(images, follower, instruction, spr)])[0]

    def fork(self) -> LowLevelRunner:
        """A runner for another episode run alongside this one: the same model (not a copy), its own chunker."""
        other = copy.copy(self)
        other.chunker = copy.deepcopy(self.chunker)
        other.chunker.reset()
        return other

    def query(self, inputs: Sequence[tuple[torch.Tensor, ...]]) -> np.ndarray:
        """One forward over several episodes' `_inputs` (batch of one each): (B, chunk, A) leader targets."""
        img, state, instr, level = (torch.cat(x) for x in zip(*inputs, strict=True))
        v = self.policy.variant
        with torch.inference_mode():
            chunks = []
            for model in (self.policy, *self.members):
                out = model(img, state, instr if v.instruction else None, level if v.spr else None)
                chunks.append(model.denormalize_actions(out.actions, state))
            return torch.stack(chunks).mean(0).cpu().numpy()

    @staticmethod
    def step_batch(
        runners: Sequence[LowLevelRunner], requests: Sequence[tuple[Any, Mapping[str, Any], Any, float | None]]
    ) -> list[dict[str, np.ndarray]]:
        """One tick of several episodes' runners (`fork`s of one: one model), (images, follower, instruction,
        SPR) each: the runners whose chunker needs a new chunk share one forward pass; the others read their
        chunks, and build no inputs (their images are never asked for)."""
        model = runners[0].policy
        if any(r.policy is not model for r in runners):
            raise ValueError("low-level runner: step_batch steps the forks of one runner (one model), not several")
        asking = [i for i, r in enumerate(runners) if r.chunker.needs_query()]
        chunks: dict[int, np.ndarray] = {}
        if asking:
            rows = runners[0].query([runners[i]._inputs(*requests[i]) for i in asking])
            chunks = dict(zip(asking, rows, strict=True))
        out = []
        for i, r in enumerate(runners):
            action = r.chunker.step(lambda i=i: chunks[i])
            j = r.spec.n_joints
            out.append({q: action[k * j : (k + 1) * j] for k, q in enumerate(r.spec.quantities)})
        return out
