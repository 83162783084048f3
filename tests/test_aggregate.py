"""The aggregate stage's parts (bihil/aggregate/): rollout seeds, the frame recorder in the real loop, the
simulator-check labels, the cut of a stalled rollout, the rollout file, which high level the evaluation
reads. The stage end to end through the pipeline and Prefect is in tests/test_pipeline.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bihil.aggregate.rollouts import (
    FrameRecorder,
    load_rollout,
    oracle_labels,
    round_jobs,
    to_series,
    with_rounds,
    write_rollout,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_rollout_seeds_are_new_states_and_rounds_do_not_share_them(make_cfg):
    from bihil.eval.closed_loop import trial_plan
    from bihil.seeds import training_seeds

    cfg = make_cfg("aggregate.rollouts_per_configuration=3", "eval.trials_per_configuration=5")
    r1, r2 = round_jobs(cfg, "bihil", "bihil", 1), round_jobs(cfg, "bihil", "bihil", 2)
    assert [(j.configuration, j.index) for j in r1] == [(c, i) for c in ("left", "right") for i in range(3)]
    assert [j.index for j in r2] == [3, 4, 5, 3, 4, 5]  # round 2 continues the stream
    seeds = [j.seed for j in r1 + r2]
    assert len(set(seeds)) == 12
    assert not set(seeds) & (training_seeds(cfg) | {t.seed for t in trial_plan(cfg, "bihil")})
    assert [j.seed for j in round_jobs(cfg, "bihil", "bihil", 1)] == seeds[:6]  # reproducible
    # On the evaluation's own stream the rollouts would be the evaluation's trials: refused.
    same = make_cfg("aggregate.seed_stream=7919", "eval.seed_stream=7919")
    with pytest.raises(ValueError, match="change aggregate.seed_stream"):
        round_jobs(same, "bihil", "bihil", 1)
    # The evaluation refuses them too, whichever stage reads the seeds first (the aggregate stage's
    # fingerprint leaves the trial plan out, so a cached aggregation does not check a new one).
    trial_plan(make_cfg("aggregate.rounds=1", "aggregate.seed_stream=31337"), "bihil")  # other streams: fine
    clash = make_cfg("aggregate.rounds=1", "aggregate.seed_stream=7919", "eval.seed_stream=7919")
    with pytest.raises(ValueError, match="which an aggregation rollout uses; change eval.seed_stream"):
        trial_plan(clash, "bihil")


def test_oracle_labels_follow_the_checks_with_the_demos_lag(make_cfg):
    from bihil.eval.policies import OracleHighLevel
    from bihil.sim.operator import SubtaskSpan

    cfg = make_cfg()
    names = [s["name"] for s in cfg["task"]["subtasks"]]
    oracle = OracleHighLevel(cfg)
    # The demo: subtask 0's check passed at 3 s, its segment ended at 5 s (lag 2 s); subtask 1 took 4 s.
    oracle.set_timing(
        [SubtaskSpan(names[0], "", 0.0, 5.0), SubtaskSpan(names[1], "", 5.0, 9.0)], {names[0]: 3.0, names[1]: 9.0}
    )
    # The rollout: check 0 passed at 4 s, so the command moves on at 6 s; frames every 0.5 s.
    times = np.arange(0.0, 10.0, 0.5)
    done = (times >= 4.0).astype(int)
    subtask, spr, t_in = oracle_labels(oracle, times, done)
    assert subtask.tolist() == [0] * 12 + [1] * 8
    np.testing.assert_allclose(spr[:12], np.minimum(times[:12] / 5.0, 1.0), atol=1e-6)
    np.testing.assert_allclose(spr[12:], (times[12:] - 6.0) / 4.0, atol=1e-6)
    # The time in the subtask, unclipped: 1.1 = 5.5 s into a 5 s subtask (the arm lingered past the demo).
    np.testing.assert_allclose(t_in[11], 1.1, atol=1e-6)
    np.testing.assert_allclose(t_in[12:], (times[12:] - 6.0) / 4.0, atol=1e-6)


def _rollout(t_in, n_cameras=2, dim=4):
    n = len(t_in)
    arrays = {
        "t": np.arange(n) * 0.1,
        "n_completed": np.zeros(n, np.int64),
        "embeddings": np.random.default_rng(0).normal(size=(n, n_cameras, dim)).astype(np.float32),
        "subtask": np.zeros(n, np.int64),
        "spr": np.linspace(0, 1, n).astype(np.float32),
        "t_in": np.asarray(t_in, np.float32),
    }
    meta = {"round_index": 1, "configuration": "left", "index": 3, "seed": 11}
    return arrays, meta


def test_a_stalled_rollout_is_cut_and_a_short_one_dropped():
    arrays, meta = _rollout([0.2, 0.6, 1.0, 1.4, 1.6, 1.2, 0.1, 0.2])
    ep = to_series({**arrays, "meta": meta}, stall_factor=1.5, min_frames=3, frame_rate_hz=10.0)
    assert ep.n_frames == 4  # up to the first frame past 1.5x the demo's duration, and never past it
    assert ep.episode_id == "rollout_r1_left_003" and ep.configuration == "left" and ep.frame_rate_hz == 10.0
    np.testing.assert_array_equal(ep.embeddings, arrays["embeddings"][:4])
    assert to_series({**arrays, "meta": meta}, stall_factor=1.5, min_frames=5, frame_rate_hz=10.0) is None
    assert to_series({**arrays, "meta": meta}, stall_factor=2.0, min_frames=5, frame_rate_hz=10.0).n_frames == 8


def test_a_rollout_keeps_the_follower_state_a_state_high_level_trains_on(tmp_path):
    arrays, meta = _rollout([0.1, 0.2, 0.3, 0.4])
    pos = np.arange(20, dtype=np.float32).reshape(4, 5)
    write_rollout(tmp_path / "r.npz", {**arrays, "follower_position": pos, "follower_effort": -pos}, meta)
    back = load_rollout(tmp_path / "r.npz")
    np.testing.assert_array_equal(back["follower_effort"], -pos)
    high = {"state_quantities": ["effort", "position"], "state_joints": [4]}
    ep = to_series(back, stall_factor=1.5, min_frames=2, frame_rate_hz=10.0, high=high)
    np.testing.assert_array_equal(ep.state, np.stack([-pos[:, 4], pos[:, 4]], 1))
    assert to_series(back, stall_factor=1.5, min_frames=2, frame_rate_hz=10.0).state is None  # images only
    with pytest.raises(ValueError, match="holds no follower state"):
        to_series({**arrays, "meta": meta}, stall_factor=1.5, min_frames=2, frame_rate_hz=10.0, high=high)


def test_rollout_file_round_trip_and_bad_files_name_the_file(tmp_path):
    arrays, meta = _rollout([0.1, 0.2, 0.3])
    path = tmp_path / "r" / "left_003.npz"
    write_rollout(path, arrays, meta)
    back = load_rollout(path)
    assert back["meta"] == {"format": 1, **meta}
    for k, v in arrays.items():
        np.testing.assert_array_equal(back[k], v)
    assert [p.name for p in path.parent.iterdir()] == ["left_003.npz"]  # no temporary left behind

    torn = tmp_path / "torn.npz"
    torn.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"torn\.npz: not a readable rollout file"):
        load_rollout(torn)
    short = tmp_path / "short.npz"
    np.savez(short, t=arrays["t"], meta=np.array("{}"))
    with pytest.raises(ValueError, match=r"short\.npz: rollout file lacks \['n_completed'"):
        load_rollout(short)
    with pytest.raises(ValueError, match="rollout arrays"):
        write_rollout(tmp_path / "bad.npz", {"t": arrays["t"]}, meta)
    assert not (tmp_path / "bad.npz").exists()


def test_the_evaluation_reads_the_last_rounds_high_level(make_cfg):
    from bihil.eval.policies import high_run_dir
    from bihil.eval.stage import missing_models

    cfg = make_cfg()
    runs = high_run_dir(cfg, "bihil").parents[2]
    assert high_run_dir(cfg, "bihil") == runs / "balls" / "high" / "bihil"
    agg = make_cfg("aggregate.rounds=2")
    assert high_run_dir(agg, "bihil") == runs / "balls" / "aggregate" / "bihil" / "round_2" / "high"
    assert high_run_dir(with_rounds(agg, 1), "bihil") == runs / "balls" / "aggregate" / "bihil" / "round_1" / "high"
    assert high_run_dir(with_rounds(agg, 0), "bihil") == high_run_dir(cfg, "bihil")
    assert any("aggregate/bihil/round_2/high" in m for m in missing_models(agg, ["bihil"]))


def test_every_trained_high_level_is_aggregated_and_an_ambiguous_one_refused(make_cfg, monkeypatch):
    from bihil.aggregate.rounds import aggregation_systems, check_config
    from bihil.eval import policies

    cfg = make_cfg()
    assert aggregation_systems(cfg) == {v: v for v in ("wo_kf_spr", "wo_spr", "wo_kf", "bihil")}
    assert aggregation_systems(make_cfg("eval.variants=[bihil,oracle_high_bihil,bi_act]")) == {"bihil": "bihil"}
    twin = policies.VariantSpec("bihil_cmd", "Bi-HIL high, command-only low", "trained", "bihil", "command_only")
    monkeypatch.setitem(policies.VARIANTS, "bihil_cmd", twin)
    with pytest.raises(ValueError, match="used by bihil and bihil_cmd with different low levels"):
        aggregation_systems(make_cfg("eval.variants=[bihil,bihil_cmd]"))
    with pytest.raises(ValueError, match="aggregate.stall_factor"):
        check_config(make_cfg("aggregate.stall_factor=0"))


def test_the_frame_recorder_keeps_every_strided_frame_and_changes_no_decision(make_cfg):
    from tiny_models import tiny_low_policy

    from bihil.embed.stage import image_encoder
    from bihil.eval.closed_loop import TrialSpec, run_rollout
    from bihil.eval.policies import HierarchicalPolicy
    from bihil.policy.high_level import HighLevelPolicy, HighLevelStepper
    from bihil.policy.low_level import LowLevelRunner

    cfg = make_cfg("task.time_limit_s=2.1", "embed.frame_stride=10")
    encoder = image_encoder(cfg)
    instr = {s["instruction"]: np.full(8, i, np.float32) for i, s in enumerate(cfg["task"]["subtasks"])}

    def hierarchy():
        torch.manual_seed(0)
        n = len(cfg["task"]["subtasks"])
        high = HighLevelPolicy.from_config(cfg["high"], emb_dim=encoder.dim, n_cameras=2, n_subtasks=n).eval()
        stepper = HighLevelStepper(high, cfg["high"], float(cfg["sim"]["camera"]["rate_hz"]))
        runner = LowLevelRunner(tiny_low_policy(cfg, "bihil"))
        return HierarchicalPolicy("bihil", runner, stepper, encoder, list(instr), instr, list(cfg["task"]["cameras"]))

    trial = TrialSpec("bihil", "left", 0, 5)
    plain = run_rollout(cfg, hierarchy(), trial)
    recorder = FrameRecorder(hierarchy(), int(cfg["embed"]["frame_stride"]))
    recorded = run_rollout(cfg, recorder, trial)
    assert recorded.trace == plain.trace and recorded.end == plain.end and recorded.sim_s == plain.sim_s
    times = [t for t, _, _ in recorder.seen]
    np.testing.assert_allclose(times, np.arange(21) * 0.1, atol=1e-9)  # frames 0, 10, ..., 200 of 2.1 s
    assert {n for _, n, _ in recorder.seen} == {0} and recorder.seen[0][2].shape == (2, encoder.dim)
    first = recorder.seen[0][2]  # one embedding per camera: the two views differ
    assert np.all(np.isfinite(first)) and not np.allclose(first[0], first[1])
    # ... and the follower's state at each kept frame, as the robot's observation holds it
    assert len(recorder.follower) == 21 and all(f["position"].shape == (5,) for f in recorder.follower)
    assert set(recorder.follower[0]) == {"position", "velocity", "effort"}
    with pytest.raises(ValueError, match="no trained high level"):
        FrameRecorder(HierarchicalPolicy("bi_act", LowLevelRunner(tiny_low_policy(cfg, "bi_act"))), 10)

    # A high level with a state input is handed the follower's state at every tick of the closed loop.
    high_cfg = {**cfg["high"], "state_quantities": ["position", "effort"], "state_joints": [4]}
    torch.manual_seed(0)
    n = len(cfg["task"]["subtasks"])
    model = HighLevelPolicy.from_config(high_cfg, emb_dim=encoder.dim, n_cameras=2, n_subtasks=n, state_dim=2)
    stepper = HighLevelStepper(model.eval(), high_cfg, float(cfg["sim"]["camera"]["rate_hz"]))
    policy = HierarchicalPolicy(
        "bihil", LowLevelRunner(tiny_low_policy(cfg, "bihil")), stepper, encoder, list(instr), instr,
        list(cfg["task"]["cameras"]),
    )  # fmt: skip
    run_rollout(cfg, policy, trial)
    seen = policy.high.stepper._seen_state
    assert len(seen) == len(policy.high.stepper._frames) >= 2  # one state per high tick (1 Hz over 2.1 s)
    assert all(v.shape == (2,) and np.all(np.isfinite(v)) for v in seen.values())
