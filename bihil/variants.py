"""The one registry of what the pipeline trains and compares: the high-level variants (the paper's ablation
switches), the low-level variants (which inputs the low level reads), and the systems (`eval.variants`) that pair
a high level with a low level, plus the oracles. The pipeline trains what the systems in `eval.variants` need
(`training_variants`), the evaluation builds each system's policy from its entry, the report names it by its
label. Adding an ablation is one entry here.

Pure data: no model, no simulator (it sits below every layer, docs/architecture.md)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

# High-level variant -> its ablation switches (`high.use_keyframes`, `high.use_spr`), as in the paper's
# "Model Comparison" table.
HIGH_VARIANTS: dict[str, dict[str, bool]] = {
    "bihil": {"use_keyframes": True, "use_spr": True},
    "wo_spr": {"use_keyframes": True, "use_spr": False},
    "wo_kf": {"use_keyframes": False, "use_spr": True},
    "wo_kf_spr": {"use_keyframes": False, "use_spr": False},
}


@dataclass(frozen=True)
class LowVariant:
    instruction: bool  # SigLIP instruction: FiLM + a token
    spr: bool  # SPR level token
    force: bool  # torque in the state and in the action


LOW_VARIANTS: dict[str, LowVariant] = {
    "bihil": LowVariant(instruction=True, spr=True, force=True),
    "command_only": LowVariant(instruction=True, spr=False, force=True),
    "bi_act": LowVariant(instruction=False, spr=False, force=True),
    "bi_act_no_force": LowVariant(instruction=False, spr=False, force=False),
}

ORACLE_HIGH = "oracle"  # System.high: the simulator's subtask progress instead of a trained high level
KINDS = ("trained", "oracle", "hold")


@dataclass(frozen=True)
class System:
    name: str
    label: str  # as the paper's tables name it
    kind: str  # trained | oracle | hold (bihil.eval.policies builds each kind's policy)
    high: str | None = None  # a HIGH_VARIANTS name, ORACLE_HIGH, or None: no high level
    low: str | None = None  # a LOW_VARIANTS name

    @property
    def privileged(self) -> bool:
        """Reads the simulator (subtask checks passed, the trial's seed): an oracle, or a trained low level under
        the oracle high level. The others see what a real robot has (bihil.eval.policies.RobotObservation)."""
        return self.kind == "oracle" or self.high == ORACLE_HIGH


SYSTEMS: dict[str, System] = {
    v.name: v
    for v in (
        System("bi_act", "Bi-ACT (Baseline)", "trained", None, "bi_act"),
        System("bi_act_no_force", "Bi-ACT w/o force", "trained", None, "bi_act_no_force"),
        System("wo_kf_spr", "Bi-HIL (w/o KF&SPR)", "trained", "wo_kf_spr", "command_only"),
        System("wo_spr", "Bi-HIL (w/o SPR)", "trained", "wo_spr", "command_only"),
        System("wo_kf", "Bi-HIL (w/o KF)", "trained", "wo_kf", "bihil"),
        System("bihil", "Bi-HIL (Proposed)", "trained", "bihil", "bihil"),
        System("oracle", "Scripted operator (oracle)", "oracle"),
        # Diagnostics (not in the paper): a trained low level under the oracle high level, so a low-level
        # failure can be told apart from a high-level one.
        System("oracle_high_bihil", "Bi-HIL low level, oracle high level", "trained", ORACLE_HIGH, "bihil"),
        System(
            "oracle_high_command", "Command-only low level, oracle high level", "trained", ORACLE_HIGH, "command_only"
        ),
        System("hold", "Hold start pose", "hold"),
    )
}


def get_system(name: str) -> System:
    if name not in SYSTEMS:
        raise ValueError(f"eval.variants: unknown variant {name!r}; expected one of {sorted(SYSTEMS)}")
    return SYSTEMS[name]


def get_low_variant(name: str) -> LowVariant:
    if name not in LOW_VARIANTS:
        raise ValueError(f"low.variant: unknown variant {name!r}; expected one of {sorted(LOW_VARIANTS)}")
    return LOW_VARIANTS[name]


def high_switches(name: str) -> dict[str, bool]:
    if name not in HIGH_VARIANTS:
        raise ValueError(f"high_level: unknown variant {name!r}; known: {sorted(HIGH_VARIANTS)}")
    return dict(HIGH_VARIANTS[name])


def high_variant_name(use_keyframes: bool, use_spr: bool) -> str:
    for name, sw in HIGH_VARIANTS.items():
        if sw == {"use_keyframes": bool(use_keyframes), "use_spr": bool(use_spr)}:
            return name
    raise AssertionError("unreachable: HIGH_VARIANTS covers every switch combination")


def selection_system(low: str) -> str:
    """The system the select_low stage rolls a low-level variant's training runs out as: the low level under the
    oracle high level when it takes a high level's input (so the choice is the low level's alone), else the flat
    system itself."""
    get_low_variant(low)
    for kind in (ORACLE_HIGH, None):
        for s in SYSTEMS.values():
            if s.kind == "trained" and s.low == low and s.high == kind:
                return s.name
    raise ValueError(f"low.variant {low!r}: no system runs it under the oracle high level or alone (bihil/variants.py)")


def training_variants(systems: Iterable[str]) -> tuple[list[str], list[str]]:
    """(high-level, low-level) variants that `systems` (`eval.variants`) need, in first-use order: the one list
    of what to compare decides what to train. The oracle high level reads the simulator: it is not trained."""
    high: list[str] = []
    low: list[str] = []
    for name in systems:
        spec = get_system(name)
        if spec.high and spec.high != ORACLE_HIGH and spec.high not in high:
            high.append(spec.high)
        if spec.low and spec.low not in low:
            low.append(spec.low)
    return high, low
