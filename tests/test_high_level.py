"""High-level policy: losses, shapes per ablation, 1 Hz window samples, the stepper, rollout metrics and
plot, a tiny training run (loss falls, MLflow gets params / metrics / plot / model, resume), and the
real-data loader over a processed dataset with an embedding cache."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import torch.nn.functional as F

from bihil.policy.high_level import (
    VARIANTS,
    HighLevelPolicy,
    HighLevelStepper,
    LossWeights,
    decode_command,
    export_module,
    high_level_loss,
    variant_name,
    variant_overrides,
    weighted_bce,
    with_variant,
)
from bihil.train.high_level_dataset import (
    EpisodeSeries,
    HighLevelWindowDataset,
    SyntheticSpec,
    keyframe_targets,
    synthetic_episodes,
    window_frames,
)
from bihil.train.high_level_rollout import (
    EpisodeRollout,
    keyframe_hits,
    plot_rollout,
    rollout_episode,
    rollout_metrics,
)

SPEC = SyntheticSpec(n_subtasks=6, kinds=3, n_cameras=2, dim=8, frame_rate_hz=5.0, subtask_s=(2.0, 3.0))


def _high(make_cfg, *overrides):
    return make_cfg(*overrides)["high"]


def _policy(high, n_subtasks=6, dim=8, cameras=2) -> HighLevelPolicy:
    torch.manual_seed(0)
    return HighLevelPolicy.from_config(high, emb_dim=dim, n_cameras=cameras, n_subtasks=n_subtasks)


# --- losses ---


def test_weighted_bce_weighs_positive_terms_only():
    logits = torch.tensor([[0.3, -1.2, 2.0], [0.0, 0.5, -0.4]])
    pos = torch.ones_like(logits)
    neg = torch.zeros_like(logits)
    plain_pos = F.binary_cross_entropy_with_logits(logits, pos)
    assert torch.isclose(weighted_bce(logits, pos, 4.0), 4.0 * plain_pos)
    assert torch.isclose(weighted_bce(logits, neg, 4.0), F.binary_cross_entropy_with_logits(logits, neg))
    # A mixed target, against the formula: -[w y log s(x) + (1 - y) log(1 - s(x))], averaged.
    y = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    s = torch.sigmoid(logits)
    manual = -(3.0 * y * torch.log(s) + (1 - y) * torch.log(1 - s)).mean()
    assert torch.isclose(weighted_bce(logits, y, 3.0), manual)


def test_total_loss_is_the_weighted_sum_and_absent_heads_add_nothing():
    torch.manual_seed(1)
    out = {"cmd_logits": torch.randn(4, 6), "spr": torch.rand(4), "kf_logits": torch.randn(4, 5)}
    batch = {
        "subtask": torch.tensor([0, 1, 2, 3]),
        "spr": torch.rand(4),
        "kf_target": (torch.rand(4, 5) > 0.7),
    }
    w = LossWeights(cmd=0.5, prog=2.0, kf=3.0, kf_pos_weight=5.0)
    total, parts = high_level_loss(out, batch, w)
    ce = F.cross_entropy(out["cmd_logits"], batch["subtask"])
    mae = (out["spr"] - batch["spr"]).abs().mean()
    bce = weighted_bce(out["kf_logits"], batch["kf_target"].float(), 5.0)
    assert torch.isclose(total, 0.5 * ce + 2.0 * mae + 3.0 * bce)
    assert set(parts) == {"loss", "loss_cmd", "loss_prog", "loss_kf"}
    total_cmd, parts_cmd = high_level_loss({"cmd_logits": out["cmd_logits"]}, batch, w)
    assert torch.isclose(total_cmd, 0.5 * ce) and set(parts_cmd) == {"loss", "loss_cmd"}


def test_input_noise_only_while_training(make_cfg):
    from bihil.train.high_level import embedding_scale, make_loss_fn

    high = _high(make_cfg)
    eps = synthetic_episodes(1, SPEC)
    scale = embedding_scale(eps)
    assert torch.allclose(scale, torch.from_numpy(eps[0].embeddings.reshape(-1, 8).std(0)))
    batch = HighLevelWindowDataset(eps, high, noise=False)
    batch = {k: torch.stack([batch[i][k] for i in range(8)]) for k in batch[0]}
    model = _policy(high)
    noisy, clean = make_loss_fn(LossWeights(), scale), make_loss_fn(LossWeights())
    model.train()
    torch.manual_seed(0)
    a = noisy(model, batch)[0]
    torch.manual_seed(0)
    b = clean(model, batch)[0]
    assert not torch.isclose(a, b)  # the test profile has no dropout: only the inputs differ
    model.eval()
    assert torch.equal(noisy(model, batch)[0], clean(model, batch)[0])


# --- model shapes per ablation ---


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_outputs_per_variant(make_cfg, variant):
    high = _high(make_cfg, *variant_overrides(variant))
    model = _policy(high).eval()
    B, N, K = 3, high["window"], high["k_max"]
    window = torch.randn(B, N, 2, 8)
    memory, mask = torch.randn(B, K, 2, 8), torch.zeros(B, K, dtype=torch.bool)
    mask[0, :2] = True
    out = model(window, memory, mask)
    expected = (
        {"cmd_logits"} | ({"spr"} if high["use_spr"] else set()) | ({"kf_logits"} if high["use_keyframes"] else set())
    )
    assert set(out) == expected
    assert out["cmd_logits"].shape == (B, 6)
    if high["use_spr"]:
        assert out["spr"].shape == (B,) and bool(((out["spr"] >= 0) & (out["spr"] <= 1)).all())
    if high["use_keyframes"]:
        assert out["kf_logits"].shape == (B, N)
        # Padded memory slots are ignored; filled ones are not.
        other = memory.clone()
        other[:, 2:] = 100.0
        assert torch.allclose(model(window, other, mask)["cmd_logits"], out["cmd_logits"], atol=1e-5)
        other[0, 0] = 100.0
        assert not torch.allclose(model(window, other, mask)["cmd_logits"][0], out["cmd_logits"][0])
    else:
        assert model.k_max == 0  # no memory tokens at all
    export = export_module(model)
    flat = export(*export.example_inputs(B))
    assert flat.shape == (B, max(stop for _, stop in export.output_layout().values()))


def test_variant_switches(make_cfg):
    cfg = make_cfg()
    for name, switches in VARIANTS.items():
        high = with_variant(cfg, name)["high"]
        assert {k: high[k] for k in switches} == switches and variant_name(**switches) == name
        assert make_cfg(*variant_overrides(name))["high"] == high
    assert cfg["high"]["use_keyframes"] and cfg["high"]["use_spr"]  # the copy left the original alone
    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        with_variant(cfg, "nope")


def test_wrong_window_shape_names_the_expected_one(make_cfg):
    model = _policy(_high(make_cfg))
    with pytest.raises(ValueError, match=r"expected \(B, 5, 2, 8\)"):
        model(torch.zeros(1, 4, 2, 8))


# --- samples ---


def test_windows_cover_every_phase_and_pad_with_the_phase_start():
    assert window_frames(2, 5, 10) == [2, 2, 2, 2, 2]
    assert window_frames(27, 5, 10) == [7, 7, 7, 17, 27]
    assert window_frames(57, 5, 10) == [17, 27, 37, 47, 57]


def test_dataset_items_match_the_episode(make_cfg):
    high = _high(make_cfg)
    eps = synthetic_episodes(2, SPEC)
    data = HighLevelWindowDataset(eps, high, noise=False)
    assert len(data) == sum(ep.n_frames for ep in eps)  # every frame is the current frame of one sample
    stride = data.stride
    assert stride == 5
    e, s = data.locate(len(data) - 1)
    assert (e, s) == (1, eps[1].n_frames - 1)
    item = data[len(data) - 1]
    frames = window_frames(s, high["window"], stride)
    assert torch.equal(item["window"], torch.from_numpy(eps[1].embeddings[frames]))
    assert int(item["subtask"]) == eps[1].subtask[s] and math.isclose(float(item["spr"]), eps[1].spr[s])
    # Noise-free memory: one keyframe per subtask end before the current tick (the latest K_max).
    n_ends_before = int((eps[1].subtask_ends + stride / 2 < s - stride + 1).sum())
    assert int(item["memory_mask"].sum()) == min(n_ends_before, high["k_max"])
    assert item["memory"].shape == (high["k_max"], 2, 8)
    # Slot 0 is the most recent keyframe.
    ends = eps[1].subtask_ends
    nearest = s % stride + np.floor((ends - s % stride) / stride + 0.5).astype(int) * stride
    assert torch.equal(item["memory"][0], torch.from_numpy(eps[1].embeddings[nearest[nearest <= s - stride][-1]]))
    # The BCE weight balances the classes: n_neg / n_pos over all window frames.
    targets = torch.stack([data[i]["kf_target"] for i in range(len(data))])
    assert math.isclose(data.kf_pos_weight(), int((targets == 0).sum()) / int((targets == 1).sum()), rel_tol=1e-9)


def test_noisy_memory_stays_in_the_past(make_cfg):
    high = _high(make_cfg, "high.mem_spurious_prob=1.0", "high.mem_jitter_ticks=2")
    eps = synthetic_episodes(1, SPEC)
    data = HighLevelWindowDataset(eps, high, noise=True)
    torch.manual_seed(0)
    for i in range(0, len(data), 7):
        _, s = data.locate(i)
        item = data[i]
        n = int(item["memory_mask"].sum())
        assert n <= high["k_max"]
        for slot in range(n):  # every memory embedding is a frame before the current one, on its grid
            hits = [f for f in range(s % data.stride, s - data.stride + 1, data.stride)
                    if torch.equal(item["memory"][slot], torch.from_numpy(eps[0].embeddings[f]))]  # fmt: skip
            assert hits, (i, slot)


def test_bad_episode_data_is_refused_by_name():
    emb = np.zeros((10, 2, 4), np.float32)
    with pytest.raises(ValueError, match="ep_x: 10 embedded frames"):
        EpisodeSeries("ep_x", emb, np.zeros(9, np.int64), np.zeros(10, np.float32), 10.0)
    emb[3, 0, 0] = np.nan
    with pytest.raises(ValueError, match="ep_y: non-finite"):
        EpisodeSeries("ep_y", emb, np.zeros(10, np.int64), np.zeros(10, np.float32), 10.0)


# --- stepper, rollout, metrics, plot ---


def test_stepper_window_and_memory_follow_the_ticks(make_cfg):
    high = _high(make_cfg)
    model = _policy(high)
    st = HighLevelStepper(model, high, frame_rate_hz=5.0)
    eps = synthetic_episodes(1, SPEC)
    outs = [st.step(f, eps[0].embeddings[f]) for f in range(3, 60, 5)]
    assert outs[0].window_frames == [3] * 5 and outs[6].window_frames == [13, 18, 23, 28, 33]
    for o in outs:
        assert all(k < o.frame_index for k in o.memory_in)  # K_t holds frames before t
        assert len(o.memory_in) <= high["k_max"] and len(o.keyframe_probs) == 5
    with pytest.raises(ValueError, match="reset"):
        st.step(3, eps[0].embeddings[3])
    with pytest.raises(ValueError, match=r"expected \(2, 8\)"):
        st.step(100, np.zeros((2, 7)))


def test_stepper_ordered_decoding_starts_at_the_first_subtask_and_never_skips(make_cfg):
    high = _high(make_cfg, "high.command_decoding=ordered")
    model = _policy(high)
    eps = synthetic_episodes(1, SPEC)
    st = HighLevelStepper(model, high, frame_rate_hz=5.0)
    free = HighLevelStepper(model, dict(high, command_decoding="argmax"), frame_rate_hz=5.0)
    frames = range(0, 60, 5)
    ordered = [st.step(f, eps[0].embeddings[f]) for f in frames]
    argmax = [free.step(f, eps[0].embeddings[f]) for f in frames]
    cmds = [o.subtask_index for o in ordered]
    assert cmds[0] == 0 and all(b - a in (0, 1) for a, b in zip(cmds, cmds[1:], strict=False))
    assert [o.subtask_index for o in argmax] == [int(o.subtask_probs.argmax()) for o in argmax]
    for o, a in zip(ordered, argmax, strict=True):  # same model, same inputs: only the reading differs
        assert np.allclose(o.subtask_probs, a.subtask_probs)
    st.reset()
    assert st.step(0, eps[0].embeddings[0]).subtask_index == 0
    with pytest.raises(ValueError, match="command_decoding"):
        HighLevelStepper(model, dict(high, command_decoding="beam"), frame_rate_hz=5.0)


def test_keyframe_hits_and_metrics():
    assert keyframe_hits([10, 52, 200], [12, 50, 100], tolerance=5) == (2, 2)
    assert keyframe_hits([], [12], tolerance=5) == (0, 0)
    r = EpisodeRollout(
        episode_id="e", phase=0, frame_rate_hz=10.0, n_frames=40, frames=np.array([0, 10, 20, 30]),
        true_subtask=np.array([0, 0, 1, 1]), pred_subtask=np.array([0, 1, 1, 0]),
        true_spr=np.array([0.0, 0.5, 0.0, 0.5]), pred_spr=np.array([0.1, 0.5, 0.2, 0.5]),
        keyframes=[14, 33], memory=[14, 33], subtask_ends=np.array([19]), uses_keyframes=True,
    )  # fmt: skip
    m = rollout_metrics([r], kf_tolerance_s=1.0)
    assert m["cmd_acc"] == 0.5 and m["cmd_acc_first_half"] == 0.5 and m["cmd_acc_second_half"] == 0.5
    assert math.isclose(m["spr_mae"], 0.075)
    assert m["kf_recall"] == 1.0 and m["kf_precision"] == 0.5


def test_rollout_and_plot(make_cfg, tmp_path):
    high = _high(make_cfg)
    ep = synthetic_episodes(1, SPEC)[0]
    r = rollout_episode(_policy(high), high, ep, phase=2)
    assert list(r.frames[:3]) == [2, 7, 12] and len(r.pred_subtask) == len(r.frames)
    path = plot_rollout(r, [f"s{i}" for i in range(6)], tmp_path / "plots" / "e.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="phase 5"):
        rollout_episode(_policy(high), high, ep, phase=5)


# --- training ---


@pytest.mark.slow
def test_tiny_training_lowers_the_loss_tracks_and_resumes(make_cfg, tmp_path, monkeypatch):
    import mlflow

    import bihil.train.high_level as hl

    # Without input noise the loss falls clearly within 40 steps (the noise has its own test).
    cfg = make_cfg("train.progress=false", "train.device=cpu", "high.emb_noise=0")
    eps = synthetic_episodes(3, SPEC)
    names = [f"s{i}" for i in range(6)]
    # First attempt dies in its second validation (step 40), after the step-20 checkpoint.
    calls, real_metrics = [], hl.rollout_metrics

    def dying(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real_metrics(*args, **kwargs)

    monkeypatch.setattr(hl, "rollout_metrics", dying)
    with pytest.raises(KeyboardInterrupt):
        hl.train_high_level(cfg, eps[:2], eps[2:], subtask_names=names, run_dir=tmp_path / "run")
    monkeypatch.setattr(hl, "rollout_metrics", real_metrics)
    # Started again with the same config: it resumes from step 20 in the same MLflow run.
    res = hl.train_high_level(cfg, eps[:2], eps[2:], subtask_names=names, run_dir=tmp_path / "run")
    assert res.fit.resumed_from == 20 and res.fit.step == 40
    client = mlflow.tracking.MlflowClient()
    history = client.get_metric_history(res.run_id, "train/loss")
    # One run; the steps after the last checkpoint (25..40) were logged by both attempts.
    assert sorted({m.step for m in history}) == list(range(5, 41, 5))
    by_step = {m.step: m.value for m in history}  # the resumed attempt's values (logged last)
    assert by_step[40] < 0.7 * by_step[5], by_step
    assert {"cmd_acc", "spr_mae", "kf_recall", "kf_precision"} <= set(res.metrics)
    assert res.plots and res.plots[0].is_file()
    run = client.get_run(res.run_id)
    assert run.data.tags["variant"] == "bihil" and run.data.params["high.lr"] == str(cfg["high"]["lr"])
    assert float(run.data.params["high.kf_pos_weight_used"]) == pytest.approx(res.kf_pos_weight)
    expected = {"val/cmd_acc", "val/spr_mae", "val/kf_recall", "final/cmd_acc", "train/loss_kf"}
    assert expected <= set(run.data.metrics)
    assert [a.path for a in client.list_artifacts(res.run_id, "rollouts")] == ["rollouts/synthetic_002.png"]
    loaded = mlflow.pytorch.load_model(res.fit.model_uri)
    export = export_module(res.model.eval())
    x = export.example_inputs(2)
    assert torch.allclose(loaded(*x), export(*x), atol=1e-5)
    # The closed-loop runner's way in: the run directory's checkpoint rebuilds the same policy.
    again, extra = hl.load_high_level(tmp_path / "run")
    assert extra["subtask_names"] == names and extra["high"]["kf_threshold"] == cfg["high"]["kf_threshold"]
    assert torch.allclose(export_module(again)(*x), export(*x), atol=1e-6)


def test_command_only_variant_trains_without_memory(make_cfg, tmp_path):
    from bihil.train.high_level import train_high_level

    cfg = make_cfg(
        "train.progress=false", "train.device=cpu", "high.schedule.steps=10", *variant_overrides("wo_kf_spr")
    )
    eps = synthetic_episodes(2, SPEC)
    res = train_high_level(cfg, eps[:1], eps[1:], subtask_names=[f"s{i}" for i in range(6)],
                           run_dir=tmp_path, track=False, plot=False)  # fmt: skip
    assert res.variant == "wo_kf_spr" and set(res.metrics) >= {"cmd_acc"}
    assert "spr_mae" not in res.metrics and "kf_recall" not in res.metrics


def test_paper_profile_has_the_papers_constants():
    from bihil.config import compose_config, to_dict

    high = to_dict(compose_config(["profile=paper"]))["high"]
    assert (high["window"], high["rate_hz"], high["k_max"], high["lr"]) == (5, 1.0, 8, 1e-4)
    assert (high["w_cmd"], high["w_prog"], high["w_kf"]) == (1.0, 1.0, 1.0)


# --- real-data loader ---


class _FakeEncoder:
    """Stands in for `ImageEncoder` in `embed_episode`: embeds a flat frame as its mean brightness."""

    key = "fake-key"
    encoder_id = "fake"

    def embed_images(self, images):
        return np.stack([np.full(4, float(np.mean(img)), np.float32) for img in images])


def test_loader_reads_labels_splits_and_the_embedding_cache(make_cfg, tmp_path):
    from synthetic_dataset import frame_brightness, write_synthetic_dataset

    from bihil.data.labels import write_labels
    from bihil.data.layout import DatasetLayout
    from bihil.embed.cache import embed_episode, frame_cache_path
    from bihil.train.high_level import load_dataset_episodes

    cfg = make_cfg("high.encoder_id=fake")
    layout = DatasetLayout.from_config(cfg)
    subtasks = cfg["task"]["subtasks"][:3]
    syn = write_synthetic_dataset(layout.processed_dir, layout.raw_dir, subtasks, n_episodes=3, duration_s=2.0)
    rows = [
        {"episode_id": ep, "segment": i, "subtask_index": i, "instruction": sub["instruction"],
         "start_s": float(b[i]), "end_s": float(b[i + 1])}
        for ep, b in syn.boundaries.items() for i, sub in enumerate(subtasks)
    ]  # fmt: skip
    pq.write_table(pa.Table.from_pylist(rows), layout.annotations_path)
    write_labels(cfg)
    for ep in syn.episodes:
        embed_episode(
            layout.frames_path(ep),
            frame_cache_path(layout.processed_dir, "fake", ep),
            _FakeEncoder(),
            stride=2,
        )
    (layout.dabi_dir).mkdir(parents=True, exist_ok=True)
    split = {"train": syn.episodes[:2], "val": syn.episodes[2:]}
    (layout.dabi_dir / "splits.json").write_text(json.dumps({"by": "parent_episode", "episodes": split}))
    train, val = load_dataset_episodes(cfg)
    assert [e.episode_id for e in train] == syn.episodes[:2] and [e.episode_id for e in val] == syn.episodes[2:]
    ep = val[0]
    assert ep.frame_rate_hz == 50.0 and ep.n_frames == 100 and ep.embeddings.shape == (100, 2, 4)
    assert ep.configuration == "left"
    # Series frame i is camera frame 2 i: its embedding is that frame's brightness (JPEG-rounded).
    assert abs(ep.embeddings[10, 0, 0] - frame_brightness(20)) < 2
    bounds = syn.boundaries[ep.episode_id]
    t = np.arange(100) * 2 / 100.0
    assert list(ep.subtask) == list(np.searchsorted(bounds[1:-1], t, side="right"))
    assert len(ep.subtask_ends) == 2
    assert ep.state is None  # images only unless high.state_quantities asks
    # The follower's state at each kept frame: series frame i is camera frame 2 i at 0.02 i s, joint sample 20 i,
    # and the synthetic follower's joint 0 counts the samples (x 1 in position, x 3 in effort).
    with_state = make_cfg("high.encoder_id=fake", "high.state_quantities=[position,effort]", "high.state_joints=[0]")
    state = load_dataset_episodes(with_state)[1][0].state
    assert state.shape == (100, 2)
    assert np.array_equal(state, np.stack([20.0 * np.arange(100), 60.0 * np.arange(100)], 1))
    # A missing cache names the file.
    frame_cache_path(layout.processed_dir, "fake", syn.episodes[2]).unlink()
    with pytest.raises(FileNotFoundError, match=syn.episodes[2]):
        load_dataset_episodes(cfg)


def test_keyframe_targets_band():
    t = keyframe_targets(30, np.array([10]), radius=3)
    assert list(np.flatnonzero(t)) == [8, 9, 10, 11, 12, 13]


def test_ordered_command_decoding_stays_or_moves_to_the_next_subtask():
    probs = np.array([0.1, 0.2, 0.05, 0.6, 0.05])
    assert decode_command(probs, 1, "argmax") == 3  # the paper's argmax may skip ahead
    assert decode_command(probs, None, "ordered") == 0  # an episode starts in the first subtask
    assert decode_command(probs, 0, "ordered") == 1  # next (0.2) beats current (0.1); never jumps to 3
    assert decode_command(probs, 1, "ordered") == 1  # next (0.05) loses to current (0.2)
    assert decode_command(probs, 3, "ordered") == 3  # never goes back
    assert decode_command(np.array([0.1, 0.9]), 1, "ordered") == 1  # the last subtask stays


# --- the follower's state as an input (high.state_quantities) ---


def test_follower_state_lays_out_quantities_then_the_chosen_joints():
    from bihil.policy.high_level import follower_state

    fol = {"position": np.arange(10.0), "velocity": np.arange(10.0) + 100, "effort": np.arange(10.0) + 200}
    high = {"state_quantities": ["effort", "position"], "state_joints": [4, 9]}
    assert follower_state(fol, high).tolist() == [204, 209, 4, 9]
    rows = {q: np.stack([v, v + 1]) for q, v in fol.items()}  # an episode's rows: the same layout row by row
    assert follower_state(rows, high).tolist() == [[204, 209, 4, 9], [205, 210, 5, 10]]
    assert follower_state(fol, {"state_quantities": ["position"], "state_joints": None}).tolist() == list(range(10))
    with pytest.raises(ValueError, match="state_quantities"):
        follower_state(fol, {"state_quantities": ["torque"], "state_joints": None})
    with pytest.raises(ValueError, match="state_joints"):
        follower_state(fol, {"state_quantities": ["position"], "state_joints": [10]})
    with pytest.raises(ValueError, match="no follower 'effort'"):
        follower_state({"position": np.zeros(3)}, {"state_quantities": ["effort"], "state_joints": None})


def _state_policy(make_cfg, state_dim=2):
    high = _high(make_cfg, "high.state_quantities=[position]")
    torch.manual_seed(0)
    return HighLevelPolicy.from_config(high, emb_dim=8, n_cameras=2, n_subtasks=6, state_dim=state_dim).eval(), high


def test_the_state_reaches_the_heads_and_its_statistics_travel_with_the_weights(make_cfg):
    model, high = _state_policy(make_cfg)
    model.set_state_stats(np.array([1.0, 2.0]), np.array([0.5, 4.0]))
    w = torch.randn(1, model.window, 2, 8)
    s = torch.zeros(1, model.window, 2)
    a = model(w, state=s)["cmd_logits"]
    assert not torch.allclose(a, model(w, state=s + 3.0)["cmd_logits"])
    # z-scored inside: a state at the training mean is the zero input whatever the units
    z = model.state_proj((torch.tensor([1.0, 2.0]) - model.state_mean) / model.state_std)
    assert torch.allclose(z, model.state_proj.bias)
    with pytest.raises(ValueError, match="state None"):
        model(w)
    again = HighLevelPolicy(**model.hparams)
    again.load_state_dict(model.state_dict())
    assert torch.equal(again.state_std, model.state_std)
    assert torch.allclose(again.eval()(w, state=s)["cmd_logits"], a)
    with pytest.raises(ValueError, match="takes none"):
        _policy(high)(w, state=s)
    # the MLflow export takes the state last
    exp = export_module(model)
    inputs = exp.example_inputs()
    assert inputs[-1].shape == (2, model.window, 2) and exp(*inputs).shape[0] == 2


def test_the_stepper_windows_the_state_as_it_windows_the_frames(make_cfg):
    model, high = _state_policy(make_cfg)
    stepper = HighLevelStepper(model, high, frame_rate_hz=1.0)
    rng = np.random.default_rng(0)
    embs, states = rng.normal(size=(3, 2, 8)).astype(np.float32), rng.normal(size=(3, 2)).astype(np.float32)
    for f in range(3):
        out = stepper.step(f, embs[f], states[f])
    frames = out.window_frames
    mem, mask = memory_tensor_for(stepper, out, embs)
    direct = model(torch.from_numpy(embs[frames])[None], mem, mask, torch.from_numpy(states[frames])[None])
    assert np.allclose(out.subtask_probs, torch.softmax(direct["cmd_logits"][0], -1).detach().numpy(), atol=1e-5)
    assert stepper.state_of({"position": np.array([5.0, 6.0, 7.0])}).tolist() == [5.0, 6.0, 7.0]
    stepper.reset()
    with pytest.raises(ValueError, match="takes a state"):
        stepper.step(0, embs[0])
    with pytest.raises(ValueError, match="tick state"):
        stepper.step(0, embs[0], np.zeros(3, np.float32))


def memory_tensor_for(stepper, out, embs):
    from bihil.policy.high_level import memory_tensor

    m, k = memory_tensor(dict(enumerate(embs)), out.memory_in, stepper.k_max, embs.shape[1:])
    return torch.from_numpy(m)[None], torch.from_numpy(k)[None]


def _state_episodes(n, seed, frame_rate_hz=5.0, n_frames=40):
    """Episodes whose images say nothing (the same noise for both subtasks) and whose subtask switches at a
    random time: only the follower's state (a ramp through 1 at the switch) tells which subtask runs."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        switch = int(rng.integers(10, 30))
        emb = rng.normal(size=(n_frames, 2, 8)).astype(np.float32)
        subtask = (np.arange(n_frames) >= switch).astype(np.int64)
        spr = np.zeros(n_frames, np.float32)
        state = np.stack([np.arange(n_frames) / switch, rng.normal(size=n_frames)], 1).astype(np.float32) * 40.0
        eps.append(EpisodeSeries(f"ep{i}", emb, subtask, spr, frame_rate_hz, "left", state))
    return eps


def test_a_subtask_only_the_state_shows_is_learned_with_the_state_and_not_without(make_cfg, tmp_path):
    from bihil.train.high_level import train_high_level

    train, val = _state_episodes(12, 0), _state_episodes(4, 1)
    base = ["high.rate_hz=5.0", "high.use_keyframes=false", "high.use_spr=false", "high.schedule.steps=150"]
    subtasks = ["a", "b"]
    acc = {}
    for name, extra in (("state", ["high.state_quantities=[position]"]), ("images", [])):
        cfg = make_cfg(*base, *extra)
        eps = (train, val) if extra else ([_no_state(e) for e in train], [_no_state(e) for e in val])
        res = train_high_level(cfg, *eps, subtask_names=subtasks, run_dir=tmp_path / name, track=False, plot=False)
        acc[name] = res.metrics["cmd_acc"]
    print("held-out command accuracy:", acc)
    assert acc["state"] > 0.9 > acc["images"] + 0.1, acc
    with pytest.raises(ValueError, match="follower state"):
        HighLevelWindowDataset([_no_state(train[0])], make_cfg(*base, "high.state_quantities=[position]")["high"])


def _no_state(ep: EpisodeSeries) -> EpisodeSeries:
    return EpisodeSeries(ep.episode_id, ep.embeddings, ep.subtask, ep.spr, ep.frame_rate_hz, ep.configuration)
