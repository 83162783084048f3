"""Keyframe memory: threshold, accumulation, 1-D single linkage, cluster median, K_max; and that the memory
the training samples carry is the one the running memory builds from a perfect keyframe head."""

from __future__ import annotations

import numpy as np
import pytest

from bihil.policy.keyframe_memory import KeyframeMemory, cluster_median, limit_keyframes, single_linkage_1d
from bihil.train.high_level_dataset import MemoryNoise, keyframe_targets, label_memory, window_frames


def _mem(threshold=0.5, distance=150, k_max=8, keep="latest") -> KeyframeMemory:
    return KeyframeMemory(threshold=threshold, distance=distance, k_max=k_max, keep=keep)


def test_threshold_is_strict_and_only_window_positions_above_it_count():
    m = _mem(threshold=0.5)
    m.update(0, [100, 200, 300, 400, 500], [0.5, 0.51, 0.2, 0.99, 0.0])
    assert m.candidates == [200, 400]
    assert m.keyframes() == [200, 400]


def test_candidates_accumulate_over_ticks_and_weigh_in_the_median():
    m = _mem(distance=150)
    # Frame 300 is flagged by three ticks, 400 by one: one cluster whose median is 300.
    m.update(0, [100, 200, 300], [0, 0, 0.9])
    m.update(1, [200, 300, 400], [0, 0.9, 0.9])
    m.update(2, [300, 400, 500], [0.9, 0.1, 0.1])
    assert m.candidates == [300, 300, 400, 300]
    assert m.clusters() == [[300, 300, 300, 400]]
    assert m.keyframes() == [300]


def test_repeated_frame_in_one_window_is_one_candidate():
    m = _mem()
    m.update(0, [0, 0, 0, 0, 100], [0.9, 0.8, 0.95, 0.9, 0.1])  # padding at the episode start
    assert m.candidates == [0]


def test_single_linkage_splits_at_gaps_beyond_the_distance_and_chains():
    assert single_linkage_1d([500, 100, 200, 260], distance=100) == [[100, 200, 260], [500]]
    assert single_linkage_1d([0, 100], distance=100) == [[0, 100]]  # exactly the distance: linked
    assert single_linkage_1d([0, 101], distance=100) == [[0], [101]]
    assert single_linkage_1d([], distance=100) == []
    m = _mem(distance=100)
    m.update(0, [800, 900, 1000], [0, 0, 0.9])
    m.update(1, [1000, 1100, 1200], [0, 0, 0.9])
    assert m.keyframes() == [1000, 1200]
    m.update(2, [1100, 1200, 1300], [0.9, 0, 0])  # a later candidate between them links the two clusters
    assert m.clusters() == [[1000, 1100, 1200]] and m.keyframes() == [1100]


def test_median_is_a_candidate_lower_middle_for_even_counts():
    assert cluster_median([1, 2, 9]) == 2
    assert cluster_median([1, 2, 9, 10]) == 2
    assert cluster_median([5]) == 5
    with pytest.raises(ValueError, match="empty"):
        cluster_median([])


@pytest.mark.parametrize(("keep", "expected"), [("latest", [300, 400, 500]), ("earliest", [100, 200, 300])])
def test_k_max_limit(keep, expected):
    m = _mem(distance=50, k_max=3, keep=keep)
    m.update(0, [100, 200, 300, 400, 500], [0.9] * 5)
    assert m.all_keyframes() == [100, 200, 300, 400, 500]
    assert m.keyframes() == expected
    assert limit_keyframes([500, 100, 300], 0, keep) == []


def test_update_returns_the_new_memory_and_reset_clears_it():
    m = _mem()
    assert m.update(0, [10, 110], [0.9, 0.1]) == [10]
    m.reset()
    assert m.keyframes() == [] and m.candidates == []
    m.update(0, [5], [0.9])  # after reset, time may start again


def test_bad_inputs_are_refused_with_a_reason():
    with pytest.raises(ValueError, match="threshold"):
        _mem(threshold=1.5)
    with pytest.raises(ValueError, match="keep"):
        _mem(keep="random")
    m = _mem()
    with pytest.raises(ValueError, match="2 window frame indices but 3"):
        m.update(0, [1, 2], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="non-finite"):
        m.update(0, [1, 2], [0.1, float("nan")])
    m.update(3, [100], [0.9])
    with pytest.raises(ValueError, match="ticks must increase"):
        m.update(3, [200], [0.9])
    with pytest.raises(ValueError, match="back in time"):
        m.update(4, [50], [0.9])


def test_from_config_measures_the_distance_in_frames():
    high = {"kf_threshold": 0.4, "cluster_distance_s": 1.5, "k_max": 8, "memory_keep": "latest"}
    m = KeyframeMemory.from_config(high, frame_rate_hz=100.0)
    assert m.distance == 150 and m.threshold == 0.4 and m.k_max == 8


@pytest.mark.parametrize("k_max", [8, 3])
def test_training_memory_equals_the_running_memory_of_a_perfect_keyframe_head(k_max):
    """No noise: `label_memory` at every tick is what `KeyframeMemory` holds when the keyframe head
    outputs exactly the labels, for every phase of the 1 Hz grid."""
    stride, window = 10, 5
    ends = np.array([23, 55, 90, 97 + 25, 160])  # includes an end exactly half a tick off the grid
    n = 200
    target = keyframe_targets(n, ends, radius=stride // 2)
    for phase in range(stride):
        m = _mem(distance=1.5 * stride, k_max=k_max)
        for tick, s in enumerate(range(phase, n, stride)):
            expected = label_memory(ends, s, stride, k_max, "latest", MemoryNoise(), np.random.default_rng(0))
            assert m.keyframes() == expected, (phase, s)
            frames = window_frames(s, window, stride)
            m.update(tick, frames, target[frames])
        assert len(m.all_keyframes()) == len(ends)


def test_every_end_has_one_positive_grid_frame_per_phase():
    stride = 10
    ends = np.array([23, 55, 95])
    target = keyframe_targets(120, ends, radius=stride // 2)
    for phase in range(stride):
        grid = np.arange(phase, 120, stride)
        assert target[grid].sum() == len(ends), phase
