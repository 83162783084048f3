"""The one registry of variants (bihil/variants.py): consistent, and what the pipeline, the evaluation and the
report read."""

from __future__ import annotations

import pytest

from bihil import variants
from bihil.eval import policies
from bihil.policy import high_level, low_level


def test_every_system_names_registered_levels():
    for s in variants.SYSTEMS.values():
        assert s.kind in variants.KINDS, s
        assert s.high in (None, variants.ORACLE_HIGH) or s.high in variants.HIGH_VARIANTS, s
        assert (s.low in variants.LOW_VARIANTS) == (s.kind == "trained"), s
    names = {(sw["use_keyframes"], sw["use_spr"]) for sw in variants.HIGH_VARIANTS.values()}
    assert len(names) == len(variants.HIGH_VARIANTS) == 4  # one variant per switch combination


def test_the_levels_and_the_evaluation_read_the_registry():
    assert policies.VARIANTS is variants.SYSTEMS
    assert high_level.VARIANTS is variants.HIGH_VARIANTS and low_level.VARIANTS is variants.LOW_VARIANTS
    with pytest.raises(ValueError, match="eval.variants: unknown variant 'nope'"):
        variants.get_system("nope")
    with pytest.raises(ValueError, match="low.variant: unknown variant 'nope'"):
        low_level.get_variant("nope")


def test_one_new_entry_is_trained_and_evaluated(monkeypatch):
    """Adding an ablation is one entry: the pipeline then trains its levels."""
    monkeypatch.setitem(
        variants.SYSTEMS,
        "wo_kf_cmd",
        variants.System("wo_kf_cmd", "w/o KF, command-only", "trained", "wo_kf", "command_only"),
    )
    assert variants.training_variants(["bihil", "wo_kf_cmd", "oracle"]) == (
        ["bihil", "wo_kf"],
        ["bihil", "command_only"],
    )
    assert policies.get_variant("wo_kf_cmd").label == "w/o KF, command-only"
