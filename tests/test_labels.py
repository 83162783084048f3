"""Per-step labels: the paper's SPR, its 10 levels, keyframe targets, subtask index."""

from __future__ import annotations

import numpy as np
import pytest

from bihil.data.labels import (
    Segments,
    active_segment,
    boundary_steps,
    keyframe_targets,
    spr,
    spr_bin,
    step_labels,
)

CFG = {"n_spr_bins": 10, "keyframe_tolerance_steps": 2, "keyframe_at_final_end": True, "spr_restart_at_retry": False}


def three_segments() -> Segments:
    # 0.00-1.00 s subtask 0, 1.00-1.50 s subtask 1, 1.50-3.00 s subtask 2
    return Segments(
        start_s=np.array([0.0, 1.0, 1.5]),
        end_s=np.array([1.0, 1.5, 3.0]),
        subtask_index=np.array([0, 1, 2]),
        instruction=["a", "b", "c"],
    )


def test_spr_is_the_papers_equation_inside_a_segment():
    t = np.array([2.0, 2.5, 3.0, 3.75, 4.0])
    np.testing.assert_allclose(spr(t, np.full(5, 2.0), np.full(5, 4.0)), [0.0, 0.25, 0.5, 0.875, 1.0])


def test_spr_resets_to_zero_at_each_new_subtask_and_reaches_one_at_its_end():
    t = np.arange(300) / 100.0  # 100 Hz steps over 3 s
    lab = step_labels(t, three_segments(), CFG)
    seg = three_segments()
    for s in range(3):
        rows = np.flatnonzero(lab["segment"] == s)
        start, end = seg.start_s[s], seg.end_s[s]
        assert t[rows[0]] == pytest.approx(start)  # the step at a segment's start belongs to it ...
        assert lab["spr"][rows[0]] == 0.0  # ... at p = 0 (reset)
        expected = (t[rows] - start) / (end - start)
        np.testing.assert_allclose(lab["spr"][rows], expected, atol=1e-6)
        assert np.all(np.diff(lab["spr"][rows]) > 0)  # strictly increasing inside the subtask
    assert lab["subtask_index"].tolist() == [0] * 100 + [1] * 50 + [2] * 150


def test_spr_is_clipped_before_the_first_and_after_the_last_segment():
    seg = Segments(np.array([0.5]), np.array([1.0]), np.array([3]), ["x"])
    lab = step_labels(np.array([0.0, 0.25, 0.75, 1.0, 1.5]), seg, CFG)
    assert lab["spr"].tolist() == [0.0, 0.0, 0.5, 1.0, 1.0]
    assert lab["subtask_index"].tolist() == [3] * 5


def test_spr_bins_are_ten_uniform_levels_with_one_in_the_top_level():
    p = np.array([0.0, 0.0999, 0.1, 0.35, 0.5, 0.8999, 0.9, 0.99, 1.0])
    assert spr_bin(p, 10).tolist() == [0, 0, 1, 3, 5, 8, 9, 9, 9]
    # every level is hit equally often by a uniform ramp
    ramp = np.arange(1000) / 1000.0
    assert np.bincount(spr_bin(ramp, 10), minlength=10).tolist() == [100] * 10


def test_spr_bin_refuses_values_outside_the_unit_interval():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        spr_bin(np.array([1.01]), 10)
    with pytest.raises(ValueError):
        spr_bin(np.array([np.nan]), 10)


def test_active_segment_switches_exactly_at_the_next_start():
    seg = three_segments()
    assert active_segment(np.array([0.999, 1.0, 1.499, 1.5, 9.0]), seg).tolist() == [0, 1, 1, 2, 2]


def test_keyframes_are_the_steps_within_tolerance_of_each_subtask_end():
    t = np.arange(300) / 100.0
    lab = step_labels(t, three_segments(), CFG)
    # ends at 1.0 s (step 100), 1.5 s (150), 3.0 s (nearest step 299): +-2 steps, clipped at the end
    expected = set(range(98, 103)) | set(range(148, 153)) | {297, 298, 299}
    assert set(np.flatnonzero(lab["keyframe"]).tolist()) == expected


def test_keyframe_at_final_end_can_be_left_out():
    t = np.arange(300) / 100.0
    lab = step_labels(t, three_segments(), {**CFG, "keyframe_at_final_end": False})
    assert not lab["keyframe"][290:].any() and lab["keyframe"][100]


def test_keyframe_targets_and_boundary_steps():
    assert keyframe_targets(10, np.array([0, 9]), 1).tolist() == [1, 1, 0, 0, 0, 0, 0, 0, 1, 1]
    assert keyframe_targets(5, np.array([2]), 0).tolist() == [0, 0, 1, 0, 0]
    t = np.array([0.0, 0.01, 0.02, 0.03])
    assert boundary_steps(t, np.array([0.014, 0.016, 0.5])).tolist() == [1, 2, 3]
    with pytest.raises(ValueError):
        keyframe_targets(5, np.array([2]), -1)


def test_segments_refuse_unsorted_or_reversed_input():
    with pytest.raises(ValueError, match="sorted"):
        Segments(np.array([1.0, 0.0]), np.array([2.0, 1.0]), np.array([0, 1]), ["a", "b"])
    with pytest.raises(ValueError, match="end after"):
        Segments(np.array([0.0]), np.array([0.0]), np.array([0]), ["a"])


def test_step_labels_need_increasing_times():
    with pytest.raises(ValueError, match="increasing"):
        step_labels(np.array([0.0, 0.0]), three_segments(), CFG)


def test_a_failed_try_ends_its_own_clock_and_the_retry_starts_again_at_zero():
    t = np.arange(300) / 100.0
    fumble = [[1.5, 2.1]]  # a try inside subtask 2 (1.5-3.0 s), fumbled, retried from 2.1 s
    lab = step_labels(t, three_segments(), {**CFG, "spr_restart_at_retry": True}, fumble)
    try_, retry = np.flatnonzero((t >= 1.5) & (t < 2.1)), np.flatnonzero(t >= 2.1)
    np.testing.assert_allclose(lab["spr"][try_], (t[try_] - 1.5) / 0.6, atol=1e-6)
    np.testing.assert_allclose(lab["spr"][retry], (t[retry] - 2.1) / 0.9, atol=1e-6)
    assert lab["spr"][retry[0]] == 0.0 and lab["spr_bin"][retry[0]] == 0
    # the subtask, the other segments and the keyframes (the subtask's end, not the try's) do not change
    plain = step_labels(t, three_segments(), CFG, fumble)
    assert lab["subtask_index"].tolist() == plain["subtask_index"].tolist()
    assert lab["keyframe"].tolist() == plain["keyframe"].tolist()
    np.testing.assert_array_equal(lab["spr"][t < 1.5], plain["spr"][t < 1.5])
    # off, one clock spans the try and the retry (the retry's first step carries 0.4)
    assert plain["spr"][retry[0]] == pytest.approx(0.4)


def test_tries_at_a_segments_edge_or_two_in_one_segment():
    t = np.arange(300) / 100.0
    on = {**CFG, "spr_restart_at_retry": True}
    # a try that ends with its segment (no retry inside it) leaves the clock alone
    edge = step_labels(t, three_segments(), on, [[0.2, 1.0]])
    np.testing.assert_array_equal(edge["spr"], step_labels(t, three_segments(), CFG)["spr"])
    # two tries in one segment: three clocks, each from 0 to 1
    two = step_labels(t, three_segments(), on, [(1.5, 2.0), (2.0, 2.5)])
    for a, b in ((1.5, 2.0), (2.0, 2.5), (2.5, 3.0)):
        rows = np.flatnonzero((t >= a - 1e-9) & (t < b - 1e-9))
        np.testing.assert_allclose(two["spr"][rows], (t[rows] - a) / (b - a), atol=1e-5)
    with pytest.raises(ValueError, match=r"episodes.parquet \(episode e1\): excluded_s = \[\[1.0\]\]: .* pairs"):
        step_labels(t, three_segments(), on, [[1.0]], "episodes.parquet (episode e1)")
