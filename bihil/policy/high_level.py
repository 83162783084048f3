"""High-level policy (paper, "High-Level Policy"): a transformer encoder over frozen image embeddings of the
last N frames of every camera plus up to K_max memory keyframes, with three heads: subtask command
(cross-entropy), subtask-level progress rate in [0, 1] (MAE) and a keyframe score per window frame
(weighted BCE). `HighLevelStepper` runs it at 1 Hz with its own `KeyframeMemory` (offline and closed loop).

Tensor conventions (shared with `bihil.train.high_level_dataset`):
- `window`: (B, N, C, D), window position 0 = oldest, N - 1 = the current frame; C cameras in config order.
- `memory`: (B, K_max, C, D), slot 0 = the most recent keyframe, padded at the end; `memory_mask` (B, K_max)
  True where a slot holds a keyframe.
- `state` (with `high.state_quantities`): (B, N, S), the follower's state at each window frame, raw (the model
  z-scores it with the training episodes' statistics it holds); `follower_state` spells its layout."""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bihil.policy.keyframe_memory import KeyframeMemory
from bihil.variants import HIGH_VARIANTS, high_switches, high_variant_name

VARIANTS = HIGH_VARIANTS  # the registry's (bihil/variants.py): name -> ablation switches
variant_name = high_variant_name


def variant_overrides(name: str) -> list[str]:
    """Hydra overrides that select one of the paper's high-level variants."""
    return [f"high.{k}={str(v).lower()}" for k, v in high_switches(name).items()]


def with_variant(cfg: Mapping[str, Any], name: str) -> dict[str, Any]:
    """A copy of a plain config with the high-level switches of variant `name` set."""
    return {**cfg, "high": {**cfg["high"], **high_switches(name)}}


# The `high` config keys the model is built from (the rest of the section is training and memory).
_CONFIG_KEYS = (
    "window",
    "k_max",
    "d_model",
    "n_layers",
    "n_heads",
    "ff_dim",
    "dropout",
    "use_keyframes",
    "use_spr",
)


def _get(section: Any, key: str) -> Any:
    return section[key] if isinstance(section, Mapping) else getattr(section, key)


def follower_state(follower: Mapping[str, np.ndarray], high: Any, where: str = "high_level") -> np.ndarray:
    """The high level's state input from the follower's joints: (..., S), quantity by quantity
    (`high.state_quantities` in order), each the joints `high.state_joints` (indices into the followers'
    joints, every follower in the recording's order; None: all). `follower[q]`: (..., J), one recorded
    quantity of every follower's joints (a `RobotObservation.follower`, or the rows of an episode)."""
    from bihil.data.layout import JOINT_QUANTITIES

    quantities = list(_get(high, "state_quantities") or [])
    joints = _get(high, "state_joints")
    bad = [q for q in quantities if q not in JOINT_QUANTITIES]
    if bad or len(set(quantities)) != len(quantities):
        raise ValueError(f"high.state_quantities={quantities}: each one of {list(JOINT_QUANTITIES)}, at most once")
    parts = []
    for q in quantities:
        if q not in follower:
            raise ValueError(f"{where}: no follower {q!r} for high.state_quantities (has {sorted(follower)})")
        v = np.asarray(follower[q], dtype=np.float32)
        if joints is not None:
            if not joints or min(joints) < 0 or max(joints) >= v.shape[-1]:
                raise ValueError(f"high.state_joints={list(joints)}: indices into the followers' {v.shape[-1]} joints")
            v = v[..., list(joints)]
        parts.append(v)
    if not parts:
        raise ValueError(f"{where}: high.state_quantities is empty; the policy takes no state")
    return np.concatenate(parts, axis=-1)


def uses_state(high: Any) -> bool:
    return bool(_get(high, "state_quantities"))


class HighLevelPolicy(nn.Module):
    def __init__(
        self,
        emb_dim: int,
        n_cameras: int,
        n_subtasks: int,
        window: int,
        k_max: int,
        d_model: int,
        n_layers: int,
        n_heads: int,
        ff_dim: int,
        dropout: float,
        use_keyframes: bool,
        use_spr: bool,
        state_dim: int = 0,
    ):
        super().__init__()
        if min(emb_dim, n_cameras, n_subtasks, window, d_model, n_layers, n_heads) < 1:
            raise ValueError("high_level: every size of the policy must be >= 1")
        if d_model % n_heads:
            raise ValueError(f"high_level: d_model {d_model} is not divisible by n_heads {n_heads}")
        self.hparams = dict(
            emb_dim=emb_dim, n_cameras=n_cameras, n_subtasks=n_subtasks, window=window, k_max=k_max,
            d_model=d_model, n_layers=n_layers, n_heads=n_heads, ff_dim=ff_dim, dropout=dropout,
            use_keyframes=use_keyframes, use_spr=use_spr, state_dim=state_dim,
        )  # fmt: skip
        self.emb_dim, self.n_cameras, self.window = emb_dim, n_cameras, window
        self.k_max = k_max if use_keyframes else 0
        self.use_keyframes, self.use_spr = use_keyframes, use_spr
        # CLIP-like embeddings come at arbitrary scale: normalise before projecting.
        self.in_norm = nn.LayerNorm(emb_dim)
        self.in_proj = nn.Linear(emb_dim, d_model)
        self.cam_emb = nn.Parameter(torch.zeros(n_cameras, d_model))
        self.pos_emb = nn.Parameter(torch.zeros(window, d_model))
        # Query tokens whose outputs feed the command and the SPR head.
        self.n_queries = 2 if use_spr else 1
        self.queries = nn.Parameter(torch.zeros(self.n_queries, d_model))
        self.type_emb = nn.Parameter(torch.zeros(2, d_model))  # 0: window frame, 1: memory keyframe
        if self.use_keyframes:
            self.slot_emb = nn.Parameter(torch.zeros(max(k_max, 1), d_model))  # recency rank
        for p in (self.cam_emb, self.pos_emb, self.queries, self.type_emb):
            nn.init.normal_(p, std=0.02)
        if self.use_keyframes:
            nn.init.normal_(self.slot_emb, std=0.02)
        layer = nn.TransformerEncoderLayer(
            d_model, n_heads, ff_dim, dropout, batch_first=True, norm_first=True, activation="gelu"
        )
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.out_norm = nn.LayerNorm(d_model)
        self.cmd_head = nn.Linear(d_model, n_subtasks)
        self.spr_head = nn.Linear(d_model, 1) if use_spr else None
        self.kf_head = nn.Linear(d_model, 1) if use_keyframes else None
        # The follower's state: one token per window frame (its position embedding, a type of its own).
        self.state_dim = int(state_dim)
        if self.state_dim < 0:
            raise ValueError(f"high_level: state_dim {state_dim} must be >= 0")
        if self.state_dim:
            self.register_buffer("state_mean", torch.zeros(self.state_dim))
            self.register_buffer("state_std", torch.ones(self.state_dim))
            self.state_proj = nn.Linear(self.state_dim, d_model)
            self.state_type = nn.Parameter(torch.zeros(d_model))
            nn.init.normal_(self.state_type, std=0.02)

    def set_state_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        """The training episodes' per-channel mean / std of the state (z-scoring inside `forward`)."""
        if not self.state_dim:
            raise ValueError("high_level: this policy takes no state")
        mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        if mean.shape != (self.state_dim,) or std.shape != (self.state_dim,) or np.any(std <= 0):
            raise ValueError(f"high_level: state statistics of shape {mean.shape} / {std.shape}, positive std")
        self.state_mean.copy_(torch.from_numpy(mean))
        self.state_std.copy_(torch.from_numpy(std))

    @classmethod
    def from_config(
        cls, high: Any, emb_dim: int, n_cameras: int, n_subtasks: int, state_dim: int = 0
    ) -> HighLevelPolicy:
        sizes = {k: _get(high, k) for k in _CONFIG_KEYS}
        return cls(emb_dim=emb_dim, n_cameras=n_cameras, n_subtasks=n_subtasks, state_dim=state_dim, **sizes)

    def forward(
        self,
        window: torch.Tensor,
        memory: torch.Tensor | None = None,
        memory_mask: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        B, N, C, D = window.shape
        if (N, C, D) != (self.window, self.n_cameras, self.emb_dim):
            raise ValueError(
                f"high_level: window of shape {tuple(window.shape)}, expected (B, {self.window}, "
                f"{self.n_cameras}, {self.emb_dim})"
            )
        w = self.in_proj(self.in_norm(window))
        w = w + self.pos_emb[None, :, None] + self.cam_emb[None, None] + self.type_emb[0]
        tokens = [self.queries.expand(B, -1, -1), w.reshape(B, N * C, -1)]
        pad = [torch.zeros(B, self.n_queries + N * C, dtype=torch.bool, device=window.device)]
        if self.use_keyframes and self.k_max > 0:
            if memory is None or memory_mask is None:
                memory = window.new_zeros(B, self.k_max, C, D)
                memory_mask = torch.zeros(B, self.k_max, dtype=torch.bool, device=window.device)
            if tuple(memory.shape) != (B, self.k_max, C, D) or tuple(memory_mask.shape) != (B, self.k_max):
                raise ValueError(
                    f"high_level: memory {tuple(memory.shape)} / mask {tuple(memory_mask.shape)}, expected "
                    f"({B}, {self.k_max}, {C}, {D}) / ({B}, {self.k_max})"
                )
            m = self.in_proj(self.in_norm(memory))
            m = m + self.slot_emb[None, : self.k_max, None] + self.cam_emb[None, None] + self.type_emb[1]
            tokens.append(m.reshape(B, self.k_max * C, -1))
            pad.append(~memory_mask.bool().repeat_interleave(C, dim=1))
        if self.state_dim:  # after the frames and the memory: the keyframe head's slice stays where it was
            if state is None or tuple(state.shape) != (B, N, self.state_dim):
                got = None if state is None else tuple(state.shape)
                raise ValueError(f"high_level: state {got}, expected ({B}, {N}, {self.state_dim})")
            z = (state.to(w.dtype) - self.state_mean) / self.state_std
            tokens.append(self.state_proj(z) + self.pos_emb[None] + self.state_type)
            pad.append(torch.zeros(B, N, dtype=torch.bool, device=window.device))
        elif state is not None:
            raise ValueError("high_level: a state was given, but this policy takes none (high.state_quantities)")
        x = self.out_norm(self.encoder(torch.cat(tokens, 1), src_key_padding_mask=torch.cat(pad, 1)))
        out = {"cmd_logits": self.cmd_head(x[:, 0])}
        if self.spr_head is not None:
            out["spr"] = torch.sigmoid(self.spr_head(x[:, 1]).squeeze(-1))
        if self.kf_head is not None:
            # One score per window frame: the mean over its cameras' tokens.
            frames = x[:, self.n_queries : self.n_queries + N * C].reshape(B, N, C, -1).mean(2)
            out["kf_logits"] = self.kf_head(frames).squeeze(-1)
        return out


@dataclass
class LossWeights:
    cmd: float = 1.0
    prog: float = 1.0
    kf: float = 1.0
    kf_pos_weight: float = 1.0

    @classmethod
    def from_config(cls, high: Any, kf_pos_weight: float) -> LossWeights:
        return cls(_get(high, "w_cmd"), _get(high, "w_prog"), _get(high, "w_kf"), float(kf_pos_weight))


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, pos_weight: float) -> torch.Tensor:
    """Keyframe loss: BCE whose positive terms weigh `pos_weight` (few window frames are keyframes)."""
    pw = torch.as_tensor(pos_weight, dtype=logits.dtype, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), pos_weight=pw)


def high_level_loss(
    out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], w: LossWeights
) -> tuple[torch.Tensor, dict[str, float]]:
    """L = w_cmd CE(command) + w_prog MAE(SPR) + w_kf weighted BCE(keyframe); absent heads add nothing."""
    l_cmd = F.cross_entropy(out["cmd_logits"], batch["subtask"])
    total = w.cmd * l_cmd
    parts = {"loss_cmd": float(l_cmd.detach())}
    if "spr" in out:
        l_prog = (out["spr"] - batch["spr"]).abs().mean()
        total = total + w.prog * l_prog
        parts["loss_prog"] = float(l_prog.detach())
    if "kf_logits" in out:
        l_kf = weighted_bce(out["kf_logits"], batch["kf_target"], w.kf_pos_weight)
        total = total + w.kf * l_kf
        parts["loss_kf"] = float(l_kf.detach())
    parts["loss"] = float(total.detach())
    return total, parts


def memory_tensor(
    frame_embeddings: Mapping[int, np.ndarray] | np.ndarray,
    keyframes: Sequence[int],
    k_max: int,
    frame_shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """The memory input for ascending `keyframes`: (k_max, C, D) with slot 0 the most recent, and its mask.
    `frame_embeddings` maps a frame index to its (C, D) = `frame_shape` embedding (a dict or an array)."""
    if len(keyframes) > k_max:
        raise ValueError(f"high_level: {len(keyframes)} keyframes exceed k_max {k_max}")
    mem = np.zeros((k_max, *frame_shape), dtype=np.float32)
    mask = np.zeros(k_max, dtype=bool)
    for slot, f in enumerate(reversed(list(keyframes))):
        mem[slot] = frame_embeddings[int(f)]
        mask[slot] = True
    return mem, mask


@dataclass
class TickOutput:
    tick: int
    frame_index: int  # the current frame
    subtask_index: int
    subtask_probs: np.ndarray
    spr: float | None
    window_frames: list[int]  # oldest first
    keyframe_probs: list[float] | None
    memory_in: list[int]  # keyframes the policy saw this tick (ascending)
    memory_out: list[int] = field(default_factory=list)  # after this tick's update


COMMAND_DECODINGS = ("argmax", "ordered")


def decode_command(probs: np.ndarray, previous: int | None, decoding: str) -> int:
    """The subtask command from the head's probabilities. `ordered`: stay at `previous` or move to the next
    subtask, whichever is likelier (the first tick of an episode, `previous` None, starts at subtask 0)."""
    if decoding == "argmax":
        return int(np.argmax(probs))
    if previous is None:
        return 0
    nxt = min(previous + 1, len(probs) - 1)
    return nxt if probs[nxt] > probs[previous] else previous


class HighLevelStepper:
    """Runs the policy at its rate along one episode: feed it the current frame's embeddings each tick.

    The window holds the last N ticks' frames (the first frame repeats until N ticks have passed, as in
    training); the memory is a `KeyframeMemory` over the frames the policy has seen. A policy with a state
    input (`model.state_dim`) is also handed the follower's state at each tick (`follower_state`)."""

    def __init__(self, model: HighLevelPolicy, high: Any, frame_rate_hz: float, device: str | torch.device = "cpu"):
        self.model = model.eval()
        self.high = high  # the section it trained with: `state_of` reads the state layout from it
        self.device = torch.device(device)
        self.window = model.window
        self.k_max = model.k_max
        self.memory = KeyframeMemory.from_config(high, frame_rate_hz) if model.use_keyframes else None
        self.decoding = str(_get(high, "command_decoding"))
        if self.decoding not in COMMAND_DECODINGS:
            raise ValueError(f"high.command_decoding: {self.decoding!r}; expected one of {COMMAND_DECODINGS}")
        self.reset()

    def reset(self) -> None:
        self.tick = 0
        self._command = 0  # the episode starts in the first subtask
        self._frames: list[int] = []
        self._seen: dict[int, np.ndarray] = {}
        self._seen_state: dict[int, np.ndarray] = {}
        if self.memory is not None:
            self.memory.reset()

    def state_of(self, follower: Mapping[str, np.ndarray]) -> np.ndarray | None:
        """The policy's state input from a robot's follower state (None for a policy without one)."""
        return follower_state(follower, self.high, "high level") if self.model.state_dim else None

    def fork(self) -> HighLevelStepper:
        """A stepper for another episode run alongside this one: the same model, its own window and memory
        (what `step_batch` steps together)."""
        other = copy.copy(self)
        other.memory = copy.deepcopy(self.memory)
        other.reset()
        return other

    @torch.no_grad()
    def step(self, frame_index: int, embedding: np.ndarray, state: np.ndarray | None = None) -> TickOutput:
        return HighLevelStepper.step_batch([self], [frame_index], [embedding], None if state is None else [state])[0]

    @staticmethod
    @torch.no_grad()
    def step_batch(
        steppers: Sequence[HighLevelStepper],
        frame_indices: Sequence[int],
        embeddings: Sequence[np.ndarray],
        states: Sequence[np.ndarray] | None = None,
    ) -> list[TickOutput]:
        """One tick of several episodes' steppers (one model, `fork`s of one stepper) in one forward pass;
        `states`: each one's follower state (`follower_state`), for a policy with a state input."""
        model = steppers[0].model
        if any(s.model is not model for s in steppers):
            raise ValueError("high_level: step_batch steps the forks of one stepper (one model), not several models")
        if bool(model.state_dim) != (states is not None):
            raise ValueError(
                f"high_level: the policy takes a state of {model.state_dim} values, "
                f"{'none' if states is None else 'a state'} was given"
            )
        per = states if states is not None else [None] * len(steppers)
        ticks = [s._tick_inputs(f, e, x) for s, f, e, x in zip(steppers, frame_indices, embeddings, per, strict=True)]
        win = torch.cat([t.window for t in ticks])
        mem = mask = None
        if steppers[0].memory is not None:
            mem, mask = torch.cat([t.memory for t in ticks]), torch.cat([t.mask for t in ticks])
        state = torch.cat([t.state for t in ticks]) if states is not None else None
        out = model(win, mem, mask, state)
        return [s._tick_output(out, i, t) for i, (s, t) in enumerate(zip(steppers, ticks, strict=True))]

    def _tick_inputs(self, frame_index: int, embedding: np.ndarray, state: np.ndarray | None = None) -> _TickInputs:
        """This tick's window and memory (batch of one); the frame joins the episode's history."""
        emb = np.asarray(embedding, dtype=np.float32)
        if emb.shape != (self.model.n_cameras, self.model.emb_dim):
            raise ValueError(
                f"high_level: tick embedding of shape {emb.shape}, expected ({self.model.n_cameras}, "
                f"{self.model.emb_dim}) (cameras x embedding)"
            )
        if not np.all(np.isfinite(emb)):
            raise ValueError(f"high_level: non-finite embedding at frame {frame_index}")
        if self._frames and frame_index <= self._frames[-1]:
            raise ValueError(f"high_level: frame {frame_index} after {self._frames[-1]}; reset() between episodes")
        if state is not None:
            state = np.asarray(state, dtype=np.float32).reshape(-1)
            if state.shape != (self.model.state_dim,) or not np.all(np.isfinite(state)):
                raise ValueError(
                    f"high_level: tick state of shape {state.shape} (finite?), expected ({self.model.state_dim},)"
                )
        self._frames.append(int(frame_index))
        self._seen[int(frame_index)] = emb
        recent = self._frames[-self.window :]
        frames = [recent[0]] * (self.window - len(recent)) + recent
        win = torch.from_numpy(np.stack([self._seen[f] for f in frames]))[None].to(self.device)
        state_in = None
        if state is not None:
            self._seen_state[int(frame_index)] = state
            state_in = torch.from_numpy(np.stack([self._seen_state[f] for f in frames]))[None].to(self.device)
        memory_in: list[int] = []
        mem = mask = None
        if self.memory is not None:
            memory_in = self.memory.keyframes()
            m, k = memory_tensor(self._seen, memory_in, self.k_max, emb.shape)
            mem, mask = torch.from_numpy(m)[None].to(self.device), torch.from_numpy(k)[None].to(self.device)
        return _TickInputs(int(frame_index), frames, memory_in, win, mem, mask, state_in)

    def _tick_output(self, out: Mapping[str, torch.Tensor], row: int, tick: _TickInputs) -> TickOutput:
        """Row `row` of a (batched) forward's output: the command, SPR and keyframe scores; memory updated."""
        probs = torch.softmax(out["cmd_logits"][row], -1).cpu().numpy()
        spr = float(out["spr"][row]) if "spr" in out else None
        kf = torch.sigmoid(out["kf_logits"][row]).cpu().tolist() if "kf_logits" in out else None
        memory_out = tick.memory_in
        if self.memory is not None and kf is not None:
            memory_out = self.memory.update(self.tick, tick.window_frames, kf)
        self._command = decode_command(probs, self._command if self.tick else None, self.decoding)
        res = TickOutput(
            tick=self.tick,
            frame_index=tick.frame_index,
            subtask_index=self._command,
            subtask_probs=probs,
            spr=spr,
            window_frames=tick.window_frames,
            keyframe_probs=kf,
            memory_in=tick.memory_in,
            memory_out=memory_out,
        )
        self.tick += 1
        return res


@dataclass
class _TickInputs:
    frame_index: int
    window_frames: list[int]
    memory_in: list[int]
    window: torch.Tensor  # (1, N, C, D)
    memory: torch.Tensor | None  # (1, K_max, C, D)
    mask: torch.Tensor | None  # (1, K_max)
    state: torch.Tensor | None = None  # (1, N, S)


class HighLevelExport(nn.Module):
    """The policy with positional tensor inputs and one tensor output, for the MLflow (pt2) model:
    `forward(window)` -> (B, n_subtasks [+ 1 SPR]) for variants without keyframes; the memory variants
    (`export_module` picks) take `forward(window, memory, memory_mask)` and add N keyframe logits; a policy
    with a state input takes the (B, N, S) `state` last. Columns in that order (`output_layout()` names them)."""

    def __init__(self, policy: HighLevelPolicy):
        super().__init__()
        self.policy = policy

    def output_layout(self) -> dict[str, tuple[int, int]]:
        """Column ranges [start, stop) of each head in the output."""
        n_sub = self.policy.cmd_head.out_features
        layout, col = {"cmd_logits": (0, n_sub)}, n_sub
        if self.policy.use_spr:
            layout["spr"], col = (col, col + 1), col + 1
        if self.policy.use_keyframes:
            layout["kf_logits"] = (col, col + self.policy.window)
        return layout

    @staticmethod
    def _flat(out: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = [out["cmd_logits"]]
        if "spr" in out:
            parts.append(out["spr"][:, None])
        if "kf_logits" in out:
            parts.append(out["kf_logits"])
        return torch.cat(parts, dim=1)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return self._flat(self.policy(window))

    def example_inputs(self, batch: int = 2) -> tuple[torch.Tensor, ...]:
        p = self.policy
        device = p.in_proj.weight.device
        window = torch.zeros(batch, p.window, p.n_cameras, p.emb_dim, device=device)
        state = (torch.zeros(batch, p.window, p.state_dim, device=device),) if p.state_dim else ()
        if not p.use_keyframes or p.k_max == 0:
            return (window, *state)
        memory = torch.zeros(batch, p.k_max, p.n_cameras, p.emb_dim, device=device)
        mask = torch.zeros(batch, p.k_max, dtype=torch.bool, device=device)
        mask[:, 0] = True
        return window, memory, mask, *state


class HighLevelExportWithMemory(HighLevelExport):
    # torch.export binds inputs by signature, so the memory variant gets its own explicit one.
    def forward(self, window: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return self._flat(self.policy(window, memory, memory_mask))


class HighLevelExportWithState(HighLevelExport):
    def forward(self, window: torch.Tensor, state: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return self._flat(self.policy(window, state=state))


class HighLevelExportWithMemoryAndState(HighLevelExport):
    def forward(  # type: ignore[override]
        self, window: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor, state: torch.Tensor
    ) -> torch.Tensor:
        return self._flat(self.policy(window, memory, memory_mask, state))


def export_module(policy: HighLevelPolicy) -> HighLevelExport:
    """The export wrapper whose inputs match the variant (window [+ memory] [+ state])."""
    memory = policy.use_keyframes and policy.k_max > 0
    if policy.state_dim:
        return HighLevelExportWithMemoryAndState(policy) if memory else HighLevelExportWithState(policy)
    return HighLevelExportWithMemory(policy) if memory else HighLevelExport(policy)
