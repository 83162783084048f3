"""The low-level CVAE: EfficientNet keys, FiLM, variants, losses, chunking, data, training."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
import torch

from bihil.data.low_level_synthetic import INSTRUCTIONS, synthetic_instruction_embeddings, write_synthetic
from bihil.policy.chunking import ActionChunker
from bihil.policy.efficientnet import (
    BackboneSpec,
    EfficientNet,
    FilmEfficientNet,
    feature_hw,
    fold_batchnorm,
    load_backbone_weights,
)
from bihil.policy.keypoints import SpatialSoftmax
from bihil.policy.low_level import (
    QUANTITIES_FORCE,
    QUANTITIES_NO_FORCE,
    VARIANTS,
    LowLevelPolicy,
    LowLevelRunner,
    PolicySpec,
    cvae_loss,
    kl_divergence,
    load_policy,
    masked_l1,
    save_policy,
)
from bihil.train.low_level_dataset import LowLevelDataError, load_split

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# torchvision efficientnet_b0, from its documented architecture (MBConv table of the EfficientNet paper,
# torchvision.models.efficientnet): block -> (in, expanded, squeeze, out, kernel). Stage 1 has no expand conv.
B0_BLOCKS = {
    "1.0": (32, 32, 8, 16, 3),
    "2.0": (16, 96, 4, 24, 3),
    "2.1": (24, 144, 6, 24, 3),
    "3.0": (24, 144, 6, 40, 5),
    "3.1": (40, 240, 10, 40, 5),
    "4.0": (40, 240, 10, 80, 3),
    "4.1": (80, 480, 20, 80, 3),
    "4.2": (80, 480, 20, 80, 3),
    "5.0": (80, 480, 20, 112, 5),
    "5.1": (112, 672, 28, 112, 5),
    "5.2": (112, 672, 28, 112, 5),
    "6.0": (112, 672, 28, 192, 5),
    "6.1": (192, 1152, 48, 192, 5),
    "6.2": (192, 1152, 48, 192, 5),
    "6.3": (192, 1152, 48, 192, 5),
    "7.0": (192, 1152, 48, 320, 3),
}
TORCHVISION_B0_PARAMS = 5_288_548  # torchvision's EfficientNet_B0_Weights.IMAGENET1K_V1 "num_params"


def _bn(prefix: str, c: int) -> dict[str, tuple[int, ...]]:
    return {
        f"{prefix}.weight": (c,),
        f"{prefix}.bias": (c,),
        f"{prefix}.running_mean": (c,),
        f"{prefix}.running_var": (c,),
        f"{prefix}.num_batches_tracked": (),
    }


def torchvision_b0_keys() -> dict[str, tuple[int, ...]]:
    keys = {"features.0.0.weight": (32, 3, 3, 3), **_bn("features.0.1", 32)}
    for block, (cin, mid, sq, cout, k) in B0_BLOCKS.items():
        p = f"features.{block}.block"
        i = 0
        if mid != cin:
            keys[f"{p}.0.0.weight"] = (mid, cin, 1, 1)
            keys.update(_bn(f"{p}.0.1", mid))
            i = 1
        keys[f"{p}.{i}.0.weight"] = (mid, 1, k, k)
        keys.update(_bn(f"{p}.{i}.1", mid))
        keys[f"{p}.{i + 1}.fc1.weight"] = (sq, mid, 1, 1)
        keys[f"{p}.{i + 1}.fc1.bias"] = (sq,)
        keys[f"{p}.{i + 1}.fc2.weight"] = (mid, sq, 1, 1)
        keys[f"{p}.{i + 1}.fc2.bias"] = (mid,)
        keys[f"{p}.{i + 2}.0.weight"] = (cout, mid, 1, 1)
        keys.update(_bn(f"{p}.{i + 2}.1", cout))
    keys["features.8.0.weight"] = (1280, 320, 1, 1)
    keys.update(_bn("features.8.1", 1280))
    keys["classifier.1.weight"] = (1000, 1280)
    keys["classifier.1.bias"] = (1000,)
    return keys


def test_efficientnet_state_dict_matches_torchvision_b0():
    net = EfficientNet(classifier=True)
    got = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    want = torchvision_b0_keys()
    assert sorted(set(want) - set(got)) == [] and sorted(set(got) - set(want)) == []
    assert got == want
    assert sum(p.numel() for p in net.parameters()) == TORCHVISION_B0_PARAMS
    assert net.features(torch.zeros(1, 3, 96, 128)).shape == (1, 1280, 3, 4)


def test_backbone_weights_load_and_bad_file_is_named(tmp_path):
    src = EfficientNet(classifier=True)
    for p in src.parameters():
        torch.nn.init.normal_(p, std=0.05)
    path = tmp_path / "b0.pt"
    torch.save(src.state_dict(), path)
    film = FilmEfficientNet(BackboneSpec(), film_dim=4)
    ignored = load_backbone_weights(film.backbone, path)
    assert ignored == ["classifier.1.weight", "classifier.1.bias"]
    src.eval(), film.eval()
    x = torch.rand(1, 3, 64, 64)
    # FiLM starts as the identity, so the pretrained features come through unchanged.
    assert torch.allclose(film(x, torch.randn(1, 4)), src.features(x), atol=1e-5)
    with pytest.raises(FileNotFoundError, match="nothing_here.pt"):
        load_backbone_weights(film.backbone, tmp_path / "nothing_here.pt")
    small = FilmEfficientNet(BackboneSpec(width_mult=0.5), 0)
    with pytest.raises(ValueError, match="b0.pt"):
        load_backbone_weights(small.backbone, path)


def test_film_changes_features():
    net = FilmEfficientNet(BackboneSpec(width_mult=0.25, depth_mult=0.25), film_dim=6).eval()
    x = torch.rand(2, 3, 32, 32)
    c1, c2 = torch.randn(2, 6), torch.randn(2, 6)
    base = net(x, None)
    assert torch.equal(net(x, c1), base)  # zero-initialised generators: identity before training
    for film in net.film:
        torch.nn.init.normal_(film.proj.weight, std=0.5)
    f1, f2 = net(x, c1), net(x, c2)
    assert not torch.allclose(f1, base, atol=1e-4) and not torch.allclose(f1, f2, atol=1e-4)
    assert torch.allclose(net(x, c1), f1)  # deterministic given the condition


def _spec(variant: str, instruction_dim: int = 12) -> PolicySpec:
    v = VARIANTS[variant]
    q = QUANTITIES_FORCE if v.force else QUANTITIES_NO_FORCE
    return PolicySpec(["top", "gripper"], 5, instruction_dim if v.instruction else 0, 48, 64, list(q))


def _batch(spec: PolicySpec, b: int = 3, chunk: int = 10):
    g = torch.Generator().manual_seed(0)
    return {
        "images": torch.randint(0, 256, (b, 2, 3, 48, 64), dtype=torch.uint8, generator=g),
        "state": torch.randn(b, spec.state_dim, generator=g),
        "instruction": torch.randn(b, 12, generator=g),
        "spr_level": torch.randint(0, 10, (b,), generator=g),
        "actions": torch.randn(b, chunk, spec.action_dim, generator=g),
        "is_pad": torch.zeros(b, chunk, dtype=torch.bool),
    }


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_shapes_of_every_variant(make_cfg, variant):
    low = dict(make_cfg()["low"], variant=variant)
    spec = _spec(variant)
    model = LowLevelPolicy(low, spec)
    batch = _batch(spec)
    out = model(**batch)
    a_dim = 15 if VARIANTS[variant].force else 10
    assert spec.action_dim == a_dim
    assert out.actions.shape == (3, 10, a_dim) and out.target.shape == (3, 10, a_dim)
    assert out.mu.shape == (3, 8) and out.logvar.shape == (3, 8)
    prior = model.predict(batch["images"], batch["state"], batch["instruction"], batch["spr_level"])
    assert prior.shape == (3, 10, a_dim)
    # Conditioning reaches the output exactly for the variants that have it.
    model.eval()
    b2 = dict(batch, instruction=torch.randn(3, 12), spr_level=(batch["spr_level"] + 5) % 10)
    for f in model.backbone.film or []:
        torch.nn.init.normal_(f.proj.weight, std=0.5)
    a = model(batch["images"], batch["state"], batch["instruction"], batch["spr_level"]).actions
    b = model(b2["images"], b2["state"], b2["instruction"], b2["spr_level"]).actions
    uses_high = VARIANTS[variant].instruction or VARIANTS[variant].spr
    assert (not torch.allclose(a, b)) == uses_high


def test_missing_conditioning_is_refused(make_cfg):
    model = LowLevelPolicy(dict(make_cfg()["low"], variant="bihil"), _spec("bihil"))
    batch = _batch(_spec("bihil"))
    with pytest.raises(ValueError, match="instruction"):
        model(batch["images"], batch["state"], None, batch["spr_level"])
    with pytest.raises(ValueError, match="unknown variant"):
        LowLevelPolicy(dict(make_cfg()["low"], variant="nope"), _spec("bihil"))


def test_kl_and_masked_l1():
    assert kl_divergence(torch.zeros(4, 3), torch.zeros(4, 3)).item() == 0.0
    # KL(N(1, 1) || N(0, 1)) = 0.5 per dimension; KL(N(0, e) || N(0, 1)) = 0.5 (e - 1 - 1) per dimension.
    assert kl_divergence(torch.ones(2, 3), torch.zeros(2, 3)).item() == pytest.approx(1.5)
    assert kl_divergence(torch.zeros(1, 2), torch.ones(1, 2)).item() == pytest.approx(math.e - 2)
    pred, target = torch.zeros(2, 4, 3), torch.ones(2, 4, 3)
    pad = torch.zeros(2, 4, dtype=torch.bool)
    pad[:, 2:] = True
    pred[:, 2:] = 100.0  # padded steps are ignored whatever their error
    assert masked_l1(pred, target, pad).item() == pytest.approx(1.0)
    assert masked_l1(pred, target, None).item() > 10


def test_loss_weights_per_quantity_scale_each_channel_to_a_mean_of_one(make_cfg):
    from bihil.policy.low_level import channel_loss_weights, low_config

    spec = _spec("bihil")  # 5 joints, angle / velocity / torque
    j = spec.n_joints
    model = LowLevelPolicy(make_cfg("low.loss_weights.position=4", "low.loss_weights.effort=0")["low"], spec)
    w = model.loss_weight
    assert w.shape == (spec.action_dim,) and w.mean().item() == pytest.approx(1.0)
    assert torch.allclose(w[:j], torch.full((j,), 2.4)) and torch.allclose(w[j : 2 * j], torch.full((j,), 0.6))
    assert torch.all(w[2 * j :] == 0) and "loss_weight" not in model.state_dict()  # a training choice, not a weight
    assert torch.all(LowLevelPolicy(make_cfg()["low"], spec).loss_weight == 1)  # the default: every channel alike
    # An error only in the torque channels costs nothing with their weight at 0, and its share unweighted.
    pred, target = torch.zeros(2, 4, spec.action_dim), torch.zeros(2, 4, spec.action_dim)
    target[..., 2 * j :] = 3.0
    assert masked_l1(pred, target, None, w).item() == 0.0
    assert masked_l1(pred, target, None).item() == pytest.approx(1.0)
    no_force = dict(make_cfg("low.loss_weights.effort=0")["low"], variant="bi_act_no_force")
    assert torch.all(LowLevelPolicy(no_force, _spec("bi_act_no_force")).loss_weight == 1)  # it has no torque
    only_effort = low_config(dict(no_force, loss_weights={"position": 0, "velocity": 0, "effort": 1}))
    with pytest.raises(ValueError, match="weight 0"):
        channel_loss_weights(only_effort, _spec("bi_act_no_force"))
    with pytest.raises(ValueError, match="at least 0"):
        low_config(dict(no_force, loss_weights={"position": -1}))


def test_every_decoder_layer_is_used(make_cfg):
    low = dict(make_cfg()["low"], dec_layers=3)
    spec = _spec("bihil")
    model = LowLevelPolicy(low, spec)
    batch = _batch(spec)
    out = model(**batch)
    out.actions.abs().sum().backward()
    for i, layer in enumerate(model.decoder.layers):
        grads = [p.grad for p in layer.parameters()]
        assert all(g is not None and g.abs().sum() > 0 for g in grads), f"decoder layer {i} gets no gradient"
    model.eval()
    before = model(batch["images"], batch["state"], batch["instruction"], batch["spr_level"]).actions
    with torch.no_grad():
        model.decoder.layers[-1].linear2.weight.add_(0.5)
    after = model(batch["images"], batch["state"], batch["instruction"], batch["spr_level"]).actions
    assert not torch.allclose(before, after)


def test_chunking_executes_horizon_then_requeries():
    calls = []

    def query_at(t0):
        def q():
            calls.append(t0)
            return np.arange(6)[:, None] * np.ones((6, 2)) + 100 * t0

        return q

    ch = ActionChunker(chunk_size=6, action_dim=2, execute_horizon=4)
    out = [ch.step(query_at(t))[0] for t in range(10)]
    assert calls == [0, 4, 8]
    assert out == [0, 1, 2, 3, 400, 401, 402, 403, 800, 801]
    ch.reset()
    assert ch.step(query_at(0))[0] == 0 and ch.queries == 1
    with pytest.raises(ValueError, match="execute_horizon"):
        ActionChunker(6, 2, execute_horizon=7)
    with pytest.raises(ValueError, match="shape"):
        ActionChunker(6, 2, 1).step(lambda: np.zeros((5, 2)))


def test_temporal_ensembling_weights_older_chunks_more():
    k = 0.5
    ch = ActionChunker(chunk_size=3, action_dim=1, execute_horizon=1, temporal_ensemble=True, ensemble_k=k)
    values = [10.0, 20.0, 30.0, 40.0]
    got = [ch.step(lambda v=v: np.full((3, 1), v))[0] for v in values]
    w = np.exp(-k * np.arange(3))
    assert got[0] == 10.0
    assert got[1] == pytest.approx((w[0] * 10 + w[1] * 20) / w[:2].sum())
    assert got[2] == pytest.approx((w @ [10, 20, 30]) / w.sum())
    assert got[3] == pytest.approx((w @ [20, 30, 40]) / w.sum())  # the t=0 chunk no longer covers t=3


@pytest.fixture
def synthetic(tmp_path):
    """A 3-episode synthetic processed dataset under the `test` profile's processed dir for task balls."""
    processed = tmp_path / "processed" / "balls"
    layout = write_synthetic(processed, n_episodes=3, duration_s=0.6, n_copies=2)
    return layout, synthetic_instruction_embeddings(12)


def test_dataset_follows_the_dabi_contract(make_cfg, synthetic):
    layout, emb = synthetic
    low = dict(make_cfg()["low"], variant="bihil", chunk_size=10, action_offset=1)
    train = load_split(layout, "train", low, emb, 1)
    val = load_split(layout, "val", low, emb, 1)
    assert len(train) == 2 * 2 * 60 and len(val) == 2 * 60  # episodes x copies x steps
    assert set(train.parent) == {"syn_000", "syn_001"} and set(val.parent) == {"syn_002"}
    item = train[0]
    assert item["images"].shape == (2, 3, 48, 64) and item["images"].dtype == torch.uint8
    assert item["state"].shape == (15,) and item["actions"].shape == (10, 15)
    assert torch.equal(item["actions"][0], torch.from_numpy(train.leader[1]))  # next leader state
    assert torch.equal(item["instruction"], torch.from_numpy(emb[INSTRUCTIONS[0]]))
    # Every sample's instruction text is the one whose embedding it carries.
    texts = train.instructions()
    assert texts.shape == (len(train),) and set(texts) <= set(INSTRUCTIONS) and len(set(texts)) > 1
    for k in (0, len(train) // 2, len(train) - 1):
        assert torch.equal(train[k]["instruction"], torch.from_numpy(emb[texts[k]]))
    # The last step of the first copy: every target is past the copy's end, padded with its last state.
    last = train[59]
    assert last["is_pad"].all()
    assert torch.equal(last["actions"][-1], torch.from_numpy(train.leader[59]))
    assert not train[60]["is_pad"].any()  # the next copy starts afresh
    stats = train.norm_stats(1e-4)
    assert torch.allclose(stats.state_mean, torch.from_numpy(train.state.mean(0)), atol=1e-5)
    assert stats.state_mean.shape == (15,)
    nf = load_split(layout, "train", dict(low, variant="bi_act_no_force"), None, 3)
    assert nf[0]["state"].shape == (10,) and "instruction" not in nf[0] and len(nf) == 2 * 2 * 20
    assert set(nf.instructions()) == {""}
    with pytest.raises(LowLevelDataError, match="no embedding for instruction"):
        load_split(layout, "train", low, {"other": np.zeros(12, np.float32)}, 1)


def test_excluded_steps_are_never_targets_and_start_no_sample(make_cfg, synthetic):
    """A failed try the DABI table marks `excluded` (the scripted operator's fumble): no sample's first target
    lies in it, and a sample before it has its targets there masked like padding; what follows is learned."""
    from bihil.data.dabi import read_dabi, read_meta
    from bihil.data.splits import split_episode_ids
    from bihil.train.low_level_dataset import FrameStore, LowLevelDataset

    layout, emb = synthetic
    table = read_dabi(layout, split_episode_ids(layout, "train"))
    assert not pc.any(table["excluded"]).as_py()  # a recording without spans excludes nothing
    step = table["step"].to_numpy()
    marked = table.set_column(table.column_names.index("excluded"), "excluded", pa.array((step >= 20) & (step < 30)))
    frames = FrameStore(layout.frames_path, read_meta(layout)["cameras"])
    ds = LowLevelDataset(marked, frames, "bihil", 10, 1, emb)
    plain = LowLevelDataset(table, frames, "bihil", 10, 1, emb)
    assert len(plain) == 4 * 60 and len(ds) == 4 * 50  # per copy the samples at steps 19..28 are gone
    assert sorted(set(step[ds.rows])) == [s for s in range(60) if not 19 <= s <= 28]
    first_copy = list(ds.rows[:50])
    before, after = ds[first_copy.index(15)], ds[first_copy.index(29)]
    assert before["is_pad"].tolist() == [False] * 4 + [True] * 6  # targets 16..25: 20..25 are the try's
    assert torch.equal(before["actions"], plain[15]["actions"])  # the same targets, only masked
    assert not after["is_pad"].any()  # the retry from step 30 on is a target
    with pytest.raises(LowLevelDataError, match="every sample's first target is an excluded step"):
        LowLevelDataset(
            marked.set_column(marked.column_names.index("excluded"), "excluded", pa.array(np.ones(len(step), bool))),
            frames,
            "bihil",
            10,
            1,
            emb,
        )


BIMANUAL_ARMS = ("left/leader", "left/follower", "right/leader", "right/follower")


def test_two_pairs_are_one_state_and_one_action_quantity_by_quantity(make_cfg, tmp_path):
    """A bimanual dataset (two pairs, the DABI metadata's `arms`): the state is both followers' angles, then
    velocities, then torques, left pair first; the action the leaders' in the same layout; four cameras."""
    import pyarrow.parquet as pq

    from bihil.data.dabi import dabi_path
    from bihil.data.layout import joint_column

    cams = ("top", "side", "left_gripper", "right_gripper")
    layout = write_synthetic(tmp_path / "p", n_episodes=2, duration_s=0.3, cameras=cams, n_joints=7, arms=BIMANUAL_ARMS)
    low = dict(make_cfg()["low"], variant="bi_act", chunk_size=5, action_offset=1)
    train = load_split(layout, "train", low, None, 1)
    assert (train.followers, train.leaders) == (["left/follower", "right/follower"], ["left/leader", "right/leader"])
    item = train[0]
    assert item["images"].shape[:2] == (4, 3) and item["state"].shape == (42,) and item["actions"].shape == (5, 42)
    assert train.n_joints == 14 and train.info().cameras == list(cams)
    table = pq.read_table(dabi_path(layout, "syn_000"))

    def col(arm: str, q: str) -> np.ndarray:
        return np.asarray(table[joint_column(arm, q)][0].as_py(), np.float32)

    expected = np.concatenate([col(a, q) for q in QUANTITIES_FORCE for a in ("left/follower", "right/follower")])
    assert np.array_equal(train.state[0], expected)
    lead = np.concatenate([col(a, q) for q in QUANTITIES_FORCE for a in ("left/leader", "right/leader")])
    assert np.array_equal(train.leader[0], lead)
    assert not np.array_equal(col("left/follower", "position"), col("right/follower", "position"))


def test_a_pair_without_its_leader_is_refused_by_name(tmp_path, make_cfg):
    from bihil.data.dabi import META_NAME
    from bihil.data.layout import follower_leader_arms

    assert follower_leader_arms(["leader", "follower"]) == (["follower"], ["leader"])
    with pytest.raises(ValueError, match="right"):
        follower_leader_arms(["left/leader", "left/follower", "right/follower"])
    with pytest.raises(ValueError, match="camera"):
        follower_leader_arms(["left/leader", "left/camera"])
    layout = write_synthetic(tmp_path / "p", n_episodes=2, duration_s=0.2, arms=("left/leader", "left/follower"))
    meta_path = layout.dabi_dir / META_NAME
    import json

    meta = json.loads(meta_path.read_text())
    meta["arms"] = ["left/leader", "left/follower", "right/follower"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(LowLevelDataError, match="right"):
        load_split(layout, "train", dict(make_cfg()["low"], variant="bi_act"), None, 1)


def test_relative_angles_round_trip_and_stats_are_offsets(make_cfg, synthetic):
    """With low.relative_position the model's targets are the chunk's leader angles minus the follower's
    current angle (velocity and torque stay absolute); denormalising adds the angle back exactly."""
    layout, emb = synthetic
    low = dict(make_cfg()["low"], variant="bihil", chunk_size=10, action_offset=1, relative_position=True)
    train = load_split(layout, "train", low, emb, 1)
    stats = train.norm_stats(1e-4, relative_position=True)
    rows = train.rows
    idx = np.minimum(rows[:, None] + 1 + np.arange(10)[None], train.copy_end[rows][:, None] - 1)
    offsets = train.leader[idx].astype(np.float64)
    offsets[..., :5] -= train.state[rows][:, None, :5]
    flat = offsets.reshape(-1, 15)
    assert torch.allclose(stats.action_mean, torch.from_numpy(flat.mean(0)).float(), atol=1e-5)
    assert torch.allclose(stats.action_std, torch.from_numpy(np.maximum(flat.std(0), 1e-4)).float(), atol=1e-5)
    absolute = train.norm_stats(1e-4)
    assert torch.allclose(absolute.action_mean, torch.from_numpy(train.leader.mean(0)), atol=1e-5)
    assert not torch.allclose(stats.action_mean[:5], absolute.action_mean[:5])

    spec = _spec("bihil")
    model = LowLevelPolicy(low, spec)
    model.set_normalization(stats)
    batch = _batch(spec)
    target = model.normalize_actions(batch["actions"], batch["state"])
    expect = batch["actions"].clone()
    expect[..., :5] -= batch["state"][:, None, :5]
    assert torch.allclose(target, (expect - stats.action_mean) / stats.action_std, atol=1e-5)
    assert torch.allclose(model.denormalize_actions(target, batch["state"]), batch["actions"], atol=1e-5)
    # The same normalised output means a different absolute angle from a different follower angle.
    moved = batch["state"].clone()
    moved[:, :5] += 0.1
    shift = model.denormalize_actions(target, moved) - batch["actions"]
    assert torch.allclose(shift[..., :5], torch.full_like(shift[..., :5], 0.1), atol=1e-5)
    assert torch.allclose(shift[..., 5:], torch.zeros_like(shift[..., 5:]), atol=1e-5)
    absolute_model = LowLevelPolicy(dict(low, relative_position=False), spec)
    absolute_model.set_normalization(absolute)
    same = absolute_model.denormalize_actions(target, batch["state"])
    assert torch.allclose(absolute_model.denormalize_actions(target, moved), same)


def _noisy_and_clean(make_cfg, variant: str, **noise):
    """A model with training-time input noise (`noise`: low-config keys) and the same weights without it,
    both with no other randomness in training mode; plus a batch for the variant."""
    low = dict(make_cfg()["low"], variant=variant, dropout=0.0, backbone_stochastic_depth=0.0)
    spec = _spec(variant)
    torch.manual_seed(0)
    noisy = LowLevelPolicy(dict(low, **noise), spec)
    clean = LowLevelPolicy(low, spec)
    clean.load_state_dict(noisy.state_dict())
    return noisy, clean, _batch(spec)


def test_state_noise_only_in_training(make_cfg):
    noisy, clean, batch = _noisy_and_clean(make_cfg, "bi_act", state_noise_std=1.0)
    args = (batch["images"], batch["state"])
    assert torch.equal(clean(*args).actions, clean(*args).actions)  # no other randomness in training mode
    assert not torch.allclose(noisy(*args).actions, noisy(*args).actions)
    noisy.eval(), clean.eval()
    assert torch.equal(noisy(*args).actions, clean(*args).actions)  # the robot sees the true state


def test_spr_jitter_only_in_training_and_only_moves_the_level(make_cfg):
    jittered, clean, batch = _noisy_and_clean(make_cfg, "bihil", spr_jitter_levels=3)
    args = (batch["images"], batch["state"], batch["instruction"], batch["spr_level"])
    assert torch.equal(clean(*args).actions, clean(*args).actions)
    outs = [jittered(*args).actions for _ in range(4)]
    assert any(not torch.allclose(outs[0], o) for o in outs[1:])
    # What it sees is some level of the table: every jittered output is the clean model at a level within 3.
    n = clean.cfg.n_spr_levels
    options = [clean(*args[:3], torch.full_like(args[3], lv)).actions for lv in range(n)]
    for o in outs:
        for b, lv in enumerate(args[3].tolist()):
            near = range(max(lv - 3, 0), min(lv + 3, n - 1) + 1)
            assert any(torch.allclose(o[b], options[c][b], atol=1e-5) for c in near)
    clean.load_state_dict(jittered.state_dict())  # the batch-norm statistics moved with every call above
    jittered.eval(), clean.eval()
    assert torch.equal(jittered(*args).actions, clean(*args).actions)  # the robot uses the high level's level
    with pytest.raises(ValueError, match="spr_jitter_levels"):
        LowLevelPolicy(dataclasses.replace(clean.cfg, spr_jitter_levels=n), clean.spec)


def test_random_shift_moves_each_image_within_the_pad_and_keeps_its_content():
    from bihil.policy.image_shift import random_shift

    images = torch.zeros(64, 3, 12, 16)
    images[:, :, 6, 8] = 1.0  # one bright pixel, far from the edges
    images[:, 1] *= 0.5  # channels keep their values
    shifted = random_shift(images, 3, generator=torch.Generator().manual_seed(0))
    assert shifted.shape == images.shape
    where = shifted[:, 0].flatten(1).argmax(1)
    dy, dx = where // 16 - 6, where % 16 - 8
    assert dy.abs().max() <= 3 and dx.abs().max() <= 3
    assert len(set(zip(dy.tolist(), dx.tolist(), strict=True))) > 10  # each image on its own, not one shift for all
    assert torch.allclose(shifted.flatten(2).amax(2), torch.tensor([1.0, 0.5, 1.0]).expand(64, 3))
    assert torch.equal(random_shift(images, 0), images)
    with pytest.raises(ValueError, match="pad"):
        random_shift(images, -1)


def test_image_shift_only_in_training(make_cfg):
    shifted, clean, batch = _noisy_and_clean(make_cfg, "bi_act", image_shift_px=2)
    args = (batch["images"], batch["state"])
    assert torch.equal(clean(*args).actions, clean(*args).actions)
    assert not torch.allclose(shifted(*args).actions, shifted(*args).actions)
    clean.load_state_dict(shifted.state_dict())  # the batch-norm statistics moved with every call above
    shifted.eval(), clean.eval()
    assert torch.equal(shifted(*args).actions, clean(*args).actions)  # the robot's frames are not shifted
    with pytest.raises(ValueError, match="image_shift_px"):
        LowLevelPolicy(dataclasses.replace(clean.cfg, image_shift_px=-1), clean.spec)


def test_state_skip_starts_at_zero_and_passes_the_state_through_per_chunk_step(make_cfg):
    low = dict(make_cfg()["low"], variant="bi_act", dropout=0.0, backbone_stochastic_depth=0.0)
    spec = _spec("bi_act")
    batch = _batch(spec)
    torch.manual_seed(0)
    plain = LowLevelPolicy(low, spec).eval()
    skip = LowLevelPolicy(dict(low, state_skip=True), spec).eval()
    skip.load_state_dict(plain.state_dict(), strict=False)
    assert skip.state_skip.shape == (10, spec.action_dim, spec.state_dim)
    args = (batch["images"], batch["state"])
    assert torch.equal(skip(*args).actions, plain(*args).actions)  # zero at init: the plain model
    with torch.no_grad():  # the identity at step 0 only: that step gains the normalised state exactly
        skip.state_skip[0] = torch.eye(spec.state_dim)
    delta = skip(*args).actions - plain(*args).actions
    state_n = (batch["state"] - skip.state_mean) / skip.state_std
    assert torch.allclose(delta[:, 0], state_n, atol=1e-6) and torch.equal(delta[:, 1:], torch.zeros_like(delta[:, 1:]))
    out = skip(**batch)
    cvae_loss(out, batch["is_pad"], 1.0)[0].backward()
    assert skip.state_skip.grad.abs().sum() > 0  # it learns


def test_missing_frames_name_the_file(make_cfg, synthetic):
    layout, emb = synthetic
    layout.frames_path("syn_000").unlink()
    data = load_split(layout, "train", dict(make_cfg()["low"], variant="bi_act"), None, 1)
    with pytest.raises(LowLevelDataError, match="syn_000.parquet"):
        data[0]


def test_tiny_training_lowers_loss_and_round_trips(make_cfg, synthetic, tmp_path):
    from bihil.train.low_level import train_low_level

    _, emb = synthetic
    cfg = make_cfg("train.device=cpu", "train.progress=false")
    res = train_low_level(cfg, "bihil", track=False, embeddings=emb)
    hist = [h["train/loss"] for h in res.fit.history]
    assert hist[-1] < 0.7 * hist[0], hist
    assert res.fit.step == cfg["low"]["schedule"]["steps"]
    vm = res.fit.val_metrics
    assert {"val/l1_prior", "val/mae_position", "val/mae_effort"} <= set(vm)
    # each quantity's share of the prior L1 (equal channel counts: their mean is the whole)
    parts = [vm[f"val/l1_prior_{q}"] for q in ("position", "velocity", "effort")]
    assert sum(parts) / 3 == pytest.approx(vm["val/l1_prior"], rel=1e-5)
    # Normalisation statistics travel with the model; the saved policy reproduces the trained one.
    loaded = load_policy(res.policy_path)
    assert torch.allclose(loaded.state_mean, res.policy.state_mean) and loaded.state_std.min() > 0
    spec = loaded.spec
    batch = _batch(spec, chunk=cfg["low"]["chunk_size"])
    batch["images"] = batch["images"][..., :48, :64]
    res.policy.eval()
    want = res.policy.predict(batch["images"], batch["state"], batch["instruction"], batch["spr_level"])
    got = loaded.predict(batch["images"], batch["state"], batch["instruction"], batch["spr_level"])
    assert torch.allclose(want, got, atol=1e-6)
    # The 100 Hz runner (batch norm folded) gives the same first action as the model.
    runner = LowLevelRunner(loaded)
    imgs = [batch["images"][0, c].permute(1, 2, 0).numpy() for c in range(2)]
    j = spec.n_joints
    follower = {q: batch["state"][0, k * j : (k + 1) * j].numpy() for k, q in enumerate(spec.quantities)}
    spr = (int(batch["spr_level"][0]) + 0.5) / cfg["low"]["n_spr_levels"]
    act = runner.step(imgs, follower, batch["instruction"][0].numpy(), spr)
    assert set(act) == {"position", "velocity", "effort"}
    assert np.allclose(np.concatenate([act[q] for q in spec.quantities]), want[0, 0].numpy(), atol=1e-4)
    # Resuming a finished run does no more steps and keeps the result.
    again = train_low_level(cfg, "bihil", track=False, embeddings=emb)
    assert again.fit.resumed_from == res.fit.step and not again.fit.history


def test_output_stride_16_gives_a_finer_map_from_the_same_parameters():
    coarse, fine = (EfficientNet(BackboneSpec(0.5, 0.25, output_stride=s)) for s in (32, 16))
    assert {k: v.shape for k, v in coarse.state_dict().items()} == {k: v.shape for k, v in fine.state_dict().items()}
    fine.load_state_dict(coarse.state_dict())  # so torchvision's weights load either way
    x = torch.rand(1, 3, 48, 64)
    assert coarse.features(x).shape[-2:] == feature_hw(48, 64, BackboneSpec(output_stride=32)) == (2, 2)
    assert fine.features(x).shape[-2:] == feature_hw(48, 64, BackboneSpec(output_stride=16)) == (3, 4)
    with pytest.raises(ValueError, match="output_stride 8"):
        BackboneSpec(output_stride=8)


def test_spatial_softmax_finds_the_peak_where_it_is():
    kp = SpatialSoftmax(1, 1)
    with torch.no_grad():
        kp.detect.weight.fill_(1.0)
        kp.detect.bias.zero_()
        kp.log_temperature.fill_(math.log(0.01))  # sharp: the expectation sits on the peak
    x = torch.zeros(2, 1, 12, 16)
    x[0, 0, 0, 15] = 1.0  # top right
    x[1, 0, 6, 4] = 1.0
    xy = kp(x)
    assert xy.shape == (2, 1, 2)
    assert torch.allclose(xy[0, 0], torch.tensor([1.0, -1.0]), atol=1e-4)
    assert torch.allclose(xy[1, 0], torch.tensor([-1.0 + 2 * 4 / 15, -1.0 + 2 * 6 / 11]), atol=1e-4)


def test_keypoints_add_one_token_a_camera_that_moves_with_the_image(make_cfg):
    low = dict(make_cfg()["low"], variant="bihil", keypoints=4, keypoint_stride=4)
    spec = _spec("bihil")
    model = LowLevelPolicy(low, spec).eval()
    plain = LowLevelPolicy(dict(low, keypoints=0), spec)
    assert model.n_image_tokens == plain.n_image_tokens + len(spec.cameras)
    batch = _batch(spec)
    assert model(**batch).actions.shape == plain(**batch).actions.shape
    # The keypoint token is read off the tapped stage: shifting the image moves its coordinates.
    x = batch["images"][:, 0].float() / 255.0
    _, tapped = model.backbone.tapped(x, None, model.keypoint_stage)
    shifted = torch.roll(x, shifts=16, dims=-1)
    _, tapped2 = model.backbone.tapped(shifted, None, model.keypoint_stage)
    assert not torch.allclose(model.keypoints(tapped), model.keypoints(tapped2))
    assert plain.backbone.tapped(x, None, None)[1] is None
    with pytest.raises(ValueError, match="no MBConv stage 7"):
        model.backbone.tapped(x, None, 7)
    with pytest.raises(ValueError, match="keypoint_stride=3"):
        LowLevelPolicy(dict(low, keypoint_stride=3), spec)
    with pytest.raises(ValueError, match="keypoints=-1"):
        LowLevelPolicy(dict(low, keypoints=-1), spec)


def test_space_to_depth_sees_the_full_image_at_the_half_size_cost(tmp_path):
    plain, folded = (EfficientNet(BackboneSpec(0.5, 0.25, space_to_depth=s)) for s in (1, 2))
    shapes = {k: v.shape for k, v in plain.state_dict().items()}
    folded_shapes = {k: v.shape for k, v in folded.state_dict().items()}
    assert {k for k in shapes if shapes[k] != folded_shapes[k]} == {"features.0.0.weight"}
    assert folded_shapes["features.0.0.weight"][1] == 12
    full, half = torch.rand(1, 3, 96, 128), torch.rand(1, 3, 48, 64)
    assert folded.features(folded.fold(full)).shape == plain.features(half).shape
    assert feature_hw(96, 128, BackboneSpec(space_to_depth=2)) == feature_hw(48, 64, BackboneSpec()) == (2, 2)
    # Detail that area-averaging to the half size removes (two pixels of one 2x2 block, one up, one down)
    # reaches the folded stem.
    moved = full.clone()
    moved[..., 40, 60] += 0.5
    moved[..., 40, 61] -= 0.5
    pool = torch.nn.functional.avg_pool2d
    assert torch.allclose(pool(full, 2), pool(moved, 2))
    stem = folded.features[0].eval()
    assert (stem(folded.fold(full)) - stem(folded.fold(moved))).abs().max() > 1e-3
    with pytest.raises(ValueError, match="not a multiple"):
        folded(torch.rand(1, 3, 95, 128))
    # torchvision's stem spreads over each 2x2 block: the same as its network on the area-averaged image.
    src = EfficientNet()
    for p in src.parameters():
        torch.nn.init.normal_(p, std=0.05)
    path = tmp_path / "b0.pt"
    torch.save(src.state_dict(), path)
    net = EfficientNet(BackboneSpec(space_to_depth=2))
    load_backbone_weights(net, path)
    src.eval(), net.eval()
    want = src.features(pool(full, 2))
    assert torch.allclose(net(full), want, atol=1e-4)


def test_coordinate_channels_tell_the_stem_where_and_start_silent_on_loaded_weights(tmp_path):
    net = EfficientNet(BackboneSpec(0.5, 0.25, space_to_depth=2, coord_channels=True)).eval()
    assert net.features[0][0].weight.shape[1] == 12 + 2
    x = torch.rand(2, 3, 96, 128)
    folded = net.fold(x)
    assert folded.shape == (2, 14, 48, 64)
    assert torch.equal(folded[:, :12], torch.nn.functional.pixel_unshuffle(x, 2))
    assert folded[0, 12, 0, 0] == -1 and folded[0, 12, 0, -1] == 1 and folded[0, 13, -1, 0] == 1
    assert torch.equal(folded[:, 12, 5], folded[:, 12, 30]) and torch.equal(folded[:, 13, :, 3], folded[:, 13, :, 40])
    # Without them a uniform image gives the same features wherever one looks, away from the padded edge; with
    # them the features differ from cell to cell.
    flat = torch.full((1, 3, 96, 128), 0.5)
    plain = EfficientNet(BackboneSpec(0.5, 0.25, space_to_depth=2)).eval()
    inner = plain.features[0](plain.fold(flat))[0, :, 1:-1, 1:-1]
    assert torch.allclose(inner[:, 0, 0], inner[:, -1, -1], atol=1e-5)
    out = net.features[0](net.fold(flat))[0, :, 1:-1, 1:-1]
    assert (out[:, 0, 0] - out[:, -1, -1]).abs().max() > 1e-3
    # torchvision's weights load with zero weight on the coordinates: the same features as without them.
    src = EfficientNet()
    for p in src.parameters():
        torch.nn.init.normal_(p, std=0.05)
    path = tmp_path / "b0.pt"
    torch.save(src.state_dict(), path)
    coord = EfficientNet(BackboneSpec(space_to_depth=2, coord_channels=True))
    load_backbone_weights(coord, path)
    folded_only = EfficientNet(BackboneSpec(space_to_depth=2))
    load_backbone_weights(folded_only, path)
    coord.eval(), folded_only.eval()
    assert torch.allclose(coord(x[:1]), folded_only(x[:1]), atol=1e-5)


def test_coordinate_channels_reach_the_policy_and_survive_its_file(make_cfg, tmp_path):
    low = dict(make_cfg()["low"], variant="bihil", backbone_coord_channels=True)
    spec = _spec("bihil")
    model = LowLevelPolicy(low, spec).eval()
    plain = LowLevelPolicy(dict(low, backbone_coord_channels=False), spec)
    stem_inputs = [m.backbone.backbone.features[0][0].weight.shape[1] for m in (model, plain)]
    assert stem_inputs[0] == stem_inputs[1] + 2
    batch = _batch(spec)
    assert model(**batch).actions.shape == plain(**batch).actions.shape
    query = {k: batch[k] for k in ("images", "state", "instruction", "spr_level")}
    path = save_policy(tmp_path / "low.pt", model)
    again = load_policy(path).eval()
    assert again.backbone.backbone.coord_channels
    assert torch.allclose(again.predict(**query), model.predict(**query), atol=1e-6)


def test_fold_batchnorm_is_exact():
    net = EfficientNet(BackboneSpec(width_mult=0.25, depth_mult=0.25))
    net.train()
    net(torch.rand(4, 3, 32, 32))  # non-trivial running statistics
    net.eval()
    x = torch.rand(2, 3, 32, 32)
    want = net(x)
    assert torch.allclose(fold_batchnorm(net)(x), want, atol=1e-5)


def test_training_tracks_to_mlflow_with_model(make_cfg, synthetic):
    import mlflow

    from bihil.train.low_level import train_low_level

    cfg = make_cfg("train.device=cpu", "train.progress=false", "low.schedule.steps=5", "low.schedule.val_interval=5")
    res = train_low_level(cfg, "bi_act_no_force", track=True)
    run = mlflow.tracking.MlflowClient().get_run(res.run_id)
    assert run.data.tags["variant"] == "bi_act_no_force" and run.data.params["low.hidden_dim"] == "32"
    assert "val/l1_prior" in run.data.metrics and "train/kl" in run.data.metrics
    exported = mlflow.pytorch.load_model(res.fit.model_uri)
    spec = res.policy.spec
    batch = _batch(spec, b=2, chunk=cfg["low"]["chunk_size"])
    args = (batch["images"], batch["state"], torch.zeros(2, 1), torch.zeros(2, dtype=torch.long))
    res.policy.eval()
    want = res.policy.predict(batch["images"], batch["state"])
    assert torch.allclose(exported(*args), want, atol=1e-5)
