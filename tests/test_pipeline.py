"""The full pipeline: the stage cache (bihil/pipeline.py), the `bihil` flow end to end through Prefect's test
harness on the `test` profile (first run, a re-run that recomputes nothing, a config change that reruns
only what it affects, a failed stage retried), the deployment, the served path, Hydra multirun, Dask."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bihil import pipeline as pl

FLOWS = Path(__file__).resolve().parents[1] / "flows"

# Small but complete: embeddings of every 10th frame (the 1 Hz high level needs no more), one system to
# train and evaluate (its high and low variant), short closed-loop trials.
PIPELINE_OVERRIDES = ["embed.frame_stride=10", "eval.variants=[bihil]", "eval.time_limit_s=3.0"]


def _flow_module(name: str):
    if str(FLOWS) not in sys.path:
        sys.path.insert(0, str(FLOWS))  # flows/ is not a package: the flows run as scripts
    import importlib

    return importlib.import_module(name)


def _stage(name: str, variant: str | None = None) -> pl.Stage:
    return pl.Stage(pl.SPECS[name], variant)


# --- the cache, without Prefect ---


def test_digest_follows_content_not_timestamps(tmp_path, monkeypatch):
    a, b = tmp_path / "d" / "a.bin", tmp_path / "d" / "sub" / "b.bin"
    b.parent.mkdir(parents=True)
    a.write_bytes(b"one")
    b.write_bytes(b"two")
    (tmp_path / "d" / ".a.bin.123.tmp").write_bytes(b"half-written")  # temporaries are not outputs
    first = pl.digest_paths([tmp_path / "d"])
    assert sorted(Path(k).name for k in first.files) == ["a.bin", "b.bin"]

    a.write_bytes(b"one")  # rewritten, same content: same digest
    os.utime(a, ns=(time.time_ns(), time.time_ns() + 10**9))
    assert pl.digest_paths([tmp_path / "d"], first.files).value == first.value
    a.write_bytes(b"ONE")
    os.utime(a, ns=(time.time_ns(), time.time_ns() + 2 * 10**9))
    assert pl.digest_paths([tmp_path / "d"], first.files).value != first.value

    calls = []
    real = pl._file_sha256
    monkeypatch.setattr(pl, "_file_sha256", lambda p: calls.append(p.name) or real(p))
    again = pl.digest_paths([tmp_path / "d"])
    calls.clear()
    pl.digest_paths([tmp_path / "d"], again.files)
    assert calls == []  # unchanged (size, mtime): nothing read again

    missing = pl.digest_paths([tmp_path / "nothing"])
    (tmp_path / "nothing").mkdir()
    assert pl.digest_paths([tmp_path / "nothing"]).value != missing.value


def test_fingerprints_follow_the_config_sections_each_stage_reads(make_cfg):
    base = make_cfg(*PIPELINE_OVERRIDES)
    fp = {s.id: pl.fingerprint(base, s).value for s in pl.plan(base)}
    assert set(fp) == {"record", "convert", "annotate", "augment", "embed", "train_high.bihil",
                       "train_low.bihil", "select_low.bihil", "aggregate.bihil", "evaluate"}  # fmt: skip

    def changed(*overrides: str) -> set[str]:
        cfg = make_cfg(*PIPELINE_OVERRIDES, *overrides)
        return {s.id for s in pl.plan(cfg) if pl.fingerprint(cfg, s).value != fp[s.id]}

    # Fingerprints cover a stage's own config; what it reads from earlier stages enters as file content.
    assert changed("low.lr=0.5") == {"train_low.bihil", "select_low.bihil", "aggregate.bihil", "evaluate"}
    assert changed("high.lr=0.5") == {"train_high.bihil", "aggregate.bihil", "evaluate"}
    assert changed("data.dabi.n_copies=3") == {"augment"}
    assert changed("sim.camera.jpeg_quality=50") == {"record", "select_low.bihil", "aggregate.bihil", "evaluate"}
    assert changed("aggregate.rounds=2") == {"aggregate.bihil", "evaluate"}
    assert changed("eval.variants=[bihil,oracle]") == {"evaluate"}  # which systems: not what bihil's rounds do
    # Which trials: more of them, or fresh seeds, do not roll the systems out again; how a trial runs does.
    assert changed("eval.trials_per_configuration=7", "eval.seed_stream=31337") == {"evaluate"}
    assert changed("eval.time_limit_s=50") == {"select_low.bihil", "aggregate.bihil", "evaluate"}
    # Choosing among low-level training runs: the first run is what it was (not retrained), the choice's trials
    # are the choice's alone.
    assert changed("low.select.trials_per_configuration=3") == {"select_low.bihil", "aggregate.bihil", "evaluate"}
    two = make_cfg(*PIPELINE_OVERRIDES, "low.select.candidates=2")
    fp2 = {s.id: pl.fingerprint(two, s).value for s in pl.plan(two)}
    assert fp2["train_low.bihil"] == fp["train_low.bihil"] != fp2["train_low.bihil.candidate1"]
    assert pl.switched_off(two, _stage("select_low", "bihil")) == ""
    assert pl.switched_off(base, _stage("select_low", "bihil")) == "low.select.candidates=1"
    assert changed("train.progress=false", "runner.kind=thread", "mlflow.experiment_prefix=x") == set()
    assert changed("train.resume=false", "pipeline.server.port=4211") == set()


def test_variants_to_train_come_from_the_systems_to_evaluate(make_cfg):
    cfg = make_cfg("eval.variants=[bi_act,wo_spr,wo_kf,oracle]")
    assert pl.training_variants(cfg) == (["wo_spr", "wo_kf"], ["bi_act", "command_only", "bihil"])
    # The oracle high level reads the simulator: only its low level is trained.
    assert pl.training_variants(make_cfg("eval.variants=[oracle_high_command,wo_kf]")) == (
        ["wo_kf"],
        ["command_only", "bihil"],
    )
    ids = [s.id for s in pl.plan(cfg)]
    assert ids[5:10] == ["train_high.wo_spr", "train_high.wo_kf", "train_low.bi_act", "train_low.command_only",
                         "train_low.bihil"]  # fmt: skip
    # A variant's fingerprint sees its own switches only.
    a, b = pl.stage_config(cfg, _stage("train_high", "wo_spr")), pl.stage_config(cfg, _stage("train_high", "wo_kf"))
    assert (a["high"]["use_keyframes"], a["high"]["use_spr"]) == (True, False)
    assert (b["high"]["use_keyframes"], b["high"]["use_spr"]) == (False, True)


def test_unknown_forced_stage_is_refused_by_name(make_cfg):
    cfg = make_cfg("pipeline.force=[embed,trian_low]")
    with pytest.raises(pl.PipelineError, match="trian_low"):
        pl.check_force(cfg, pl.plan(cfg))


def test_explain_names_the_changed_keys():
    old = {"config": {"data.dabi": {"n_copies": 10}}, "inputs": "a", "code": "c", "version": "1"}
    new = {"config": {"data.dabi": {"n_copies": 3}}, "inputs": "b", "code": "c", "version": "1"}
    assert pl.explain(old, new) == "config changed: data.dabi.n_copies; inputs changed"
    assert pl.explain(None, new) == "no earlier record"
    edited = {**new, "inputs": "a", "code": "d", "code_files": {"bihil/a.py": "1", "bihil/b.py": "3"}}
    assert pl.explain({**old, "code_files": {"bihil/a.py": "1", "bihil/b.py": "2"}}, edited) == (
        "config changed: data.dabi.n_copies; code changed: bihil/b.py"
    )


def test_training_run_dir_is_reset_for_another_config_and_kept_for_a_retry(make_cfg):
    cfg = make_cfg(*PIPELINE_OVERRIDES)
    stage = _stage("train_low", "bihil")
    fp1 = pl.fingerprint(cfg, stage)
    (run_dir,) = stage.spec.outputs(cfg, stage.variant)
    assert pl.prepare_run_dir(cfg, stage, fp1) is None  # nothing there yet
    (run_dir / "checkpoints").mkdir()
    (run_dir / "checkpoints" / "last.pt").write_bytes(b"x")
    assert "resuming" in pl.prepare_run_dir(cfg, stage, fp1)
    assert (run_dir / "checkpoints" / "last.pt").exists()  # a retry resumes
    fp2 = pl.fingerprint(make_cfg(*PIPELINE_OVERRIDES, "low.lr=0.5"), stage)
    assert "removed" in pl.prepare_run_dir(cfg, stage, fp2)
    assert not (run_dir / "checkpoints").exists()  # another config trains from scratch
    assert (run_dir / pl.RUN_DIR_MARKER).read_text() == fp2.value


def test_aggregate_dir_is_kept_for_more_rounds_and_reset_for_another_config(make_cfg):
    cfg = make_cfg(*PIPELINE_OVERRIDES, "aggregate.rounds=1")
    stage = _stage("aggregate", "bihil")
    (out,) = stage.spec.outputs(cfg, stage.variant)
    pl.prepare_run_dir(cfg, stage, pl.fingerprint(cfg, stage))
    (out / "round_1").mkdir()
    more = make_cfg(*PIPELINE_OVERRIDES, "aggregate.rounds=3")
    assert pl.fingerprint(more, stage).value != pl.fingerprint(cfg, stage).value  # the stage reruns ...
    assert "resuming" in pl.prepare_run_dir(more, stage, pl.fingerprint(more, stage))
    assert (out / "round_1").is_dir()  # ... from the rounds it has
    other = make_cfg(*PIPELINE_OVERRIDES, "aggregate.rounds=3", "aggregate.stall_factor=3")
    assert "removed" in pl.prepare_run_dir(other, stage, pl.fingerprint(other, stage))
    assert not (out / "round_1").exists()


# --- the flow, end to end through Prefect's test harness ---


def _mtimes(*roots: Path) -> dict[str, int]:
    return {str(f): f.stat().st_mtime_ns for r in roots for f in r.rglob("*") if f.is_file()}


def _status(doc) -> dict[str, str]:
    return {s["id"]: s["status"] for s in doc["stages"]}


@pytest.fixture(scope="module")
def first_run(prefect_harness, tmp_path_factory):
    """One full pipeline run into a fresh tree (the tests below continue from it, in order)."""
    tmp = tmp_path_factory.mktemp("pipeline")
    dirs = [f"paths.raw_dir={tmp / 'raw'}", f"paths.processed_dir={tmp / 'processed'}",
            f"paths.runs_dir={tmp / 'runs'}", f"mlflow.tracking_uri=sqlite:///{tmp / 'mlflow.db'}"]  # fmt: skip
    overrides = ["profile=test", *dirs, *PIPELINE_OVERRIDES]
    t0 = time.perf_counter()
    doc = _flow_module("pipeline").bihil(overrides)
    return {"tmp": tmp, "overrides": overrides, "doc": doc, "wall_s": time.perf_counter() - t0}


@pytest.mark.slow
def test_first_run_runs_every_stage_and_tracks_it(first_run):
    import mlflow

    doc, tmp = first_run["doc"], first_run["tmp"]
    assert doc["status"] == "completed"
    assert _status(doc) == {**{s: "ran" for s in ("record", "convert", "annotate", "augment", "embed",
                                                   "train_high.bihil", "train_low.bihil", "evaluate")},
                            "select_low.bihil": "disabled", "aggregate.bihil": "disabled"}  # fmt: skip
    assert {s["id"]: s["reason"] for s in doc["stages"]}["aggregate.bihil"] == "aggregate.rounds=0"
    assert {s["id"]: s["reason"] for s in doc["stages"]}["select_low.bihil"] == "low.select.candidates=1"
    print("first run, wall s per stage:", {s["id"]: round(s["wall_s"], 1) for s in doc["stages"]})
    stages = {s["id"]: s for s in doc["stages"]}
    # The overrides reached the stages: the test profile's two episodes, in this test's tree.
    assert stages["record"]["report"]["episodes"] == 2
    assert sorted(p.name for p in (tmp / "raw" / "balls").glob("*.mcap")) == ["balls_000.mcap", "balls_001.mcap"]
    assert (tmp / "runs" / "balls" / "low" / "bihil" / "policy.pt").is_file()
    assert (tmp / "runs" / "balls" / "eval" / "bihil" / "report.md").is_file()
    summary = json.loads(Path(doc["summary_path"]).read_text())
    assert summary["overrides"] == first_run["overrides"] and _status(summary) == _status(doc)
    for s in doc["stages"]:  # a record beside each stage's outputs (a switched-off stage has none)
        if s["status"] == "disabled":
            assert s["record"] == ""
            continue
        rec = json.loads(Path(s["record"]).read_text())
        assert rec["fingerprint"] == s["fingerprint"] and rec["stage"] == s["id"]

    # MLflow: one experiment for the task, the pipeline's parent run, a nested run per stage, and the
    # stages' own runs (embed, training, evaluation) nested under those.
    mlflow.set_tracking_uri(f"sqlite:///{tmp / 'mlflow.db'}")
    exp = mlflow.get_experiment_by_name("bihil-balls")
    runs = mlflow.search_runs([exp.experiment_id], output_format="list")
    by_id = {r.info.run_id: r for r in runs}
    (parent,) = [r for r in runs if r.data.tags.get("pipeline") == "true"]
    assert json.loads(parent.data.params["overrides"]) == first_run["overrides"]
    stage_runs = {r.data.tags["pipeline.stage_id"]: r for r in runs if "pipeline.stage_id" in r.data.tags}
    assert set(stage_runs) == set(stages) - {"select_low.bihil", "aggregate.bihil"}  # switched off: nothing runs
    assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in stage_runs.values())
    low = [r for r in runs if r.info.run_name == "low-bihil"]
    assert low and by_id[low[0].data.tags["mlflow.parentRunId"]].info.run_name == "stage train_low.bihil"
    assert stage_runs["train_low.bihil"].data.tags["variant"] == "bihil"


@pytest.mark.slow
def test_rerun_with_nothing_changed_recomputes_nothing(first_run):
    tmp = first_run["tmp"]
    roots = [tmp / "raw", tmp / "processed", tmp / "runs" / "balls" / "high", tmp / "runs" / "balls" / "low",
             tmp / "runs" / "balls" / "eval"]  # fmt: skip
    before = _mtimes(*roots)
    t0 = time.perf_counter()
    doc = _flow_module("pipeline").bihil(first_run["overrides"])
    wall = time.perf_counter() - t0
    off = {"select_low.bihil": "disabled", "aggregate.bihil": "disabled"}
    assert _status(doc) == {**{k: "cached" for k in _status(doc)}, **off}
    assert _mtimes(*roots) == before  # not one output file rewritten
    stages = {s["id"]: s for s in doc["stages"]}
    first = {s["id"]: s for s in first_run["doc"]["stages"]}
    assert stages["record"]["report"] == first["record"]["report"]  # the report of the run that made it
    print(f"re-run: {wall:.1f} s (first run {first_run['wall_s']:.1f} s)")
    assert wall < first_run["wall_s"] / 2


@pytest.mark.slow
def test_changed_config_reruns_only_the_stages_it_affects(first_run):
    doc = _flow_module("pipeline").bihil([*first_run["overrides"], "data.dabi.n_copies=5"])
    status = _status(doc)
    assert {k for k, v in status.items() if v == "cached"} == {"record", "convert", "annotate", "embed"}
    assert {k for k, v in status.items() if v == "ran"} == {"augment", "train_high.bihil", "train_low.bihil",
                                                            "evaluate"}  # fmt: skip
    augment = {s["id"]: s for s in doc["stages"]}["augment"]
    assert augment["reason"] == "config changed: data.dabi.n_copies"
    meta = json.loads((first_run["tmp"] / "processed" / "balls" / "dabi" / "meta.json").read_text())
    assert meta["n_copies"] == 5


@pytest.mark.slow
def test_failed_stage_is_retried_without_redoing_the_ones_before(first_run, monkeypatch):
    import bihil.data.labels as labels

    overrides = [*first_run["overrides"], "data.dabi.n_copies=5", "data.annotate.boundary_tolerance_s=0.03"]
    real = labels.write_labels

    def broken(cfg):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(labels, "write_labels", broken)
    with pytest.raises(OSError, match="simulated"):
        _flow_module("pipeline").bihil(overrides)
    summary_path = first_run["tmp"] / "runs" / "balls" / "pipeline" / "latest.json"
    failed = json.loads(summary_path.read_text())
    assert failed["status"] == "failed"
    assert _status(failed) == {"record": "cached", "convert": "cached", "annotate": "failed"}
    assert "disk full" in failed["stages"][-1]["reason"]

    monkeypatch.setattr(labels, "write_labels", real)
    doc = _flow_module("pipeline").bihil(overrides)
    status = _status(doc)
    assert status["annotate"] == "ran" and status["record"] == status["convert"] == "cached"
    # Its outputs came out byte-identical (the tolerance changed nothing here), so nothing after it reruns.
    assert {status[k] for k in ("augment", "embed", "train_high.bihil", "train_low.bihil", "evaluate")} == {"cached"}


@pytest.mark.slow
def test_switched_off_stage_is_skipped_with_a_reason(first_run):
    doc = _flow_module("pipeline").bihil([*first_run["overrides"], "pipeline.stages.evaluate=false"])
    (ev,) = [s for s in doc["stages"] if s["id"] == "evaluate"]
    assert ev["status"] == "disabled" and ev["reason"] == "pipeline.stages.evaluate=false"


@pytest.mark.slow
def test_aggregate_rolls_the_system_out_retrains_its_high_level_and_evaluation_reads_it(first_run):
    """aggregate.rounds=1: one rollout per configuration of the trained Bi-HIL system, labelled by the
    simulator's checks, a high level trained on demos + rollouts, and the evaluation on that high level."""
    import mlflow

    from bihil.aggregate.rollouts import load_rollout

    tmp = first_run["tmp"]
    overrides = [*first_run["overrides"], "aggregate.rounds=1", "aggregate.rollouts_per_configuration=1"]
    doc = _flow_module("pipeline").bihil(overrides)
    status = _status(doc)
    assert status["aggregate.bihil"] == status["evaluate"] == "ran"
    assert {k for k, v in status.items() if v == "cached"} == {"record", "convert", "annotate", "augment", "embed",
                                                               "train_high.bihil", "train_low.bihil"}  # fmt: skip
    stages = {s["id"]: s for s in doc["stages"]}
    (rnd,) = stages["aggregate.bihil"]["report"]["rounds"]
    assert [(r["configuration"], r["index"]) for r in rnd["rollouts"]] == [("left", 0), ("right", 0)]
    assert rnd["rollout_rollouts"] == 2 and rnd["rollout_kept"] == 2 and rnd["demonstrations"] == 1
    done = tmp / "runs" / "balls" / "aggregate" / "bihil" / "round_1"
    assert sorted(p.name for p in (done / "rollouts").iterdir()) == ["left_000.npz", "right_000.npz"]
    left = load_rollout(done / "rollouts" / "left_000.npz")
    # Every 10th camera frame of a 3 s trial, labelled in task order (the start pose completes nothing).
    assert len(left["t"]) == 30 and left["meta"]["seed"] == rnd["rollouts"][0]["seed"]
    assert np.all(np.diff(left["subtask"]) >= 0) and left["spr"].min() >= 0 and left["spr"].max() <= 1
    assert rnd["rollout_frames"] == 60 and (done / "trained.json").is_file()
    ckpt = done / "high" / "checkpoints" / "last.pt"
    assert ckpt.is_file()
    # The evaluation read round 1's high level: the round's checkpoint is among its recorded inputs.
    rec = json.loads(Path(stages["evaluate"]["record"]).read_text())
    assert str(ckpt) in rec["input_files"]
    # MLflow: the stage's run holds the aggregation's run, which holds the round's training run.
    mlflow.set_tracking_uri(f"sqlite:///{tmp / 'mlflow.db'}")
    exp = mlflow.get_experiment_by_name("bihil-balls")
    runs = mlflow.search_runs([exp.experiment_id], output_format="list")
    by_id = {r.info.run_id: r for r in runs}
    agg = [r for r in runs if r.info.run_name == "aggregate-bihil"][-1]
    assert by_id[agg.data.tags["mlflow.parentRunId"]].info.run_name == "stage aggregate.bihil"
    assert agg.data.metrics["rollout_success_pct"] == 0.0 and agg.data.metrics["rollouts_kept"] == 2
    (train,) = [r for r in runs if r.info.run_name == "aggregate-bihil-round1"]
    assert train.data.tags["mlflow.parentRunId"] == agg.info.run_id
    # Nothing changed: nothing reruns.
    again = _flow_module("pipeline").bihil(overrides)
    assert set(_status(again).values()) == {"cached", "disabled"}  # select_low: one training run
    # One more round keeps round 1 (its rollouts and model are what round 2 starts from) and adds round 2.
    kept = _mtimes(done)
    more = _flow_module("pipeline").bihil([*overrides, "aggregate.rounds=2"])
    status = _status(more)
    assert status["aggregate.bihil"] == status["evaluate"] == "ran"
    assert _mtimes(done) == kept
    (r1, r2) = {s["id"]: s for s in more["stages"]}["aggregate.bihil"]["report"]["rounds"]
    assert r1["rollouts"] == [] and [(r["configuration"], r["index"]) for r in r2["rollouts"]] == [
        ("left", 1),
        ("right", 1),
    ]
    assert r2["rollout_rollouts"] == 4  # round 2 trains on both rounds' rollouts
    second = json.loads(Path({s["id"]: s for s in more["stages"]}["evaluate"]["record"]).read_text())
    assert str(done.parent / "round_2" / "high" / "checkpoints" / "last.pt") in second["input_files"]


@pytest.mark.slow
def test_select_low_trains_more_runs_picks_one_in_closed_loop_and_evaluation_loads_it(first_run):
    """low.select.candidates=2: the low level's first training run stays cached (the choice does not change it),
    a second one trains with the next training seed, select_low rolls both out on the same trials of its own
    stream and writes its choice, and the evaluation reads the chosen run."""
    import mlflow

    from bihil.eval.policies import low_policy_path
    from bihil.eval.stage import model_sources

    tmp = first_run["tmp"]
    overrides = [*first_run["overrides"], "low.select.candidates=2", "low.select.trials_per_configuration=1"]
    doc = _flow_module("pipeline").bihil(overrides)
    status = _status(doc)
    assert status["train_low.bihil"] == "cached"
    assert status["train_low.bihil.candidate1"] == status["select_low.bihil"] == status["evaluate"] == "ran"
    stages = {s["id"]: s for s in doc["stages"]}
    runs_task = tmp / "runs" / "balls"
    assert stages["train_low.bihil.candidate1"]["report"]["run_dir"] == str(runs_task / "low" / "bihil.candidate1")
    sel = json.loads((runs_task / "select" / "bihil" / "selection.json").read_text())
    assert sel["system"] == "oracle_high_bihil" and [c["train_seed"] for c in sel["candidates"]] == [0, 1]
    trials = [[(o["configuration"], o["seed"]) for o in c["outcomes"]] for c in sel["candidates"]]
    assert trials[0] == trials[1] and [c for c, _ in trials[0]] == ["left", "right"]
    cfg = to_dict_of(overrides)
    eval_seeds = {t.seed for t in __import__("bihil.eval.closed_loop", fromlist=["x"]).trial_plan(cfg, "bihil")}
    assert not {sd for _, sd in trials[0]} & eval_seeds  # the choice is made on states the table does not use
    chosen = runs_task / "low" / ("bihil" if sel["chosen"] == 0 else "bihil.candidate1") / "policy.pt"
    assert low_policy_path(cfg, "bihil") == chosen and model_sources(cfg, "bihil")["low_model"] == str(chosen)
    rec = json.loads(Path(stages["evaluate"]["record"]).read_text())
    assert str(runs_task / "select" / "bihil" / "selection.json") in rec["input_files"]
    mlflow.set_tracking_uri(f"sqlite:///{tmp / 'mlflow.db'}")
    exp = mlflow.get_experiment_by_name("bihil-balls")
    (run,) = mlflow.search_runs([exp.experiment_id], filter_string="tags.stage = 'select_low'", output_format="list")
    assert run.data.params["chosen"] == str(sel["chosen"]) and "successes/1" in run.data.metrics
    (second,) = mlflow.search_runs([exp.experiment_id], filter_string="attributes.run_name = 'low-bihil-candidate1'",
                                   output_format="list")  # fmt: skip
    assert second.data.params["train.seed"] == "1" and second.data.tags["candidate"] == "1"  # the next seed
    again = _flow_module("pipeline").bihil(overrides)
    assert set(_status(again).values()) == {"cached", "disabled"}


def to_dict_of(overrides: list[str]) -> dict:
    from bihil.config import compose_config, to_dict

    return to_dict(compose_config(overrides))


@pytest.mark.slow
def test_training_stages_run_side_by_side_in_worker_processes(first_run):
    """pipeline.train_workers=2: the two training stages (their config changed) train in two processes at
    once, with their records, outcomes in pipeline order and MLflow runs nested as in the serial path."""
    import mlflow

    overrides = [*first_run["overrides"], "pipeline.train_workers=2", "train.keep_checkpoints=1"]
    doc = _flow_module("pipeline").bihil(overrides)
    status = _status(doc)
    assert list(status)[5:7] == ["train_high.bihil", "train_low.bihil"]
    assert status["train_high.bihil"] == status["train_low.bihil"] == status["evaluate"] == "ran"
    stages = {s["id"]: s for s in doc["stages"]}
    for sid in ("train_high.bihil", "train_low.bihil"):
        rec = json.loads(Path(stages[sid]["record"]).read_text())
        assert rec["fingerprint"] == stages[sid]["fingerprint"] and stages[sid]["report"]["steps"] > 0
    mlflow.set_tracking_uri(f"sqlite:///{first_run['tmp'] / 'mlflow.db'}")
    exp = mlflow.get_experiment_by_name("bihil-balls")
    runs = mlflow.search_runs([exp.experiment_id], output_format="list")
    by_id = {r.info.run_id: r for r in runs}
    stage_run = by_id[stages["train_low.bihil"]["mlflow_run_id"]]
    parent = by_id[stage_run.data.tags["mlflow.parentRunId"]]
    assert parent.data.tags.get("pipeline") == "true" and stage_run.data.tags["variant"] == "bihil"
    trained = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == stage_run.info.run_id]
    assert [r.info.run_name for r in trained] == ["low-bihil"]
    assert stage_run.data.metrics["wall_s"] > 0
    # The same again: cached in the parallel path too.
    again = _flow_module("pipeline").bihil(overrides)
    assert set(_status(again).values()) == {"cached", "disabled"}


def test_low_offline_reads_the_pipelines_low_level_on_its_held_out_split(first_run, capsys):
    """bench/low_offline.py (what docs/results.md cites for "which arm works when") on this pipeline's Bi-HIL
    low level: one line per subtask and follower arm of the held-out split, every sample counted once."""
    import importlib.util

    import numpy as np

    from bihil.config import compose_config, to_dict
    from bihil.data.layout import DatasetLayout
    from bihil.embed.stage import instruction_embeddings
    from bihil.train.low_level_dataset import load_split

    spec = importlib.util.spec_from_file_location("bench_low_offline", FLOWS.parent / "bench" / "low_offline.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(["bihil", *first_run["overrides"]])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("balls bihil, held-out samples every 10th step")
    rows = [ln.split() for ln in lines[1:]]
    cfg = to_dict(compose_config(first_run["overrides"]))
    layout = DatasetLayout.from_config(cfg)
    val = load_split(layout, "val", {**cfg["low"], "variant": "bihil"}, instruction_embeddings(cfg, layout), 10)
    with_targets = sum(not val[k]["is_pad"].all() for k in range(len(val)))
    names = {s["name"] for s in cfg["task"]["subtasks"]}
    assert rows and all(r[0] in names and r[1] == "follower" for r in rows)
    assert sum(int(r[2]) for r in rows) == with_targets
    assert all(np.isfinite(float(r[3])) and float(r[3]) >= 0 for r in rows)


def test_deployment_is_bihil_full_pipeline_with_an_overrides_parameter(prefect_harness):
    mod = _flow_module("pipeline")
    dep = mod.bihil.to_deployment(name=mod.DEPLOYMENT_NAME)
    assert f"{mod.bihil.name}/{dep.name}" == "bihil/full-pipeline"
    assert dep.entrypoint.endswith("flows/pipeline.py:bihil")
    from prefect.utilities.callables import parameter_schema

    schema = parameter_schema(mod.bihil).model_dump()["properties"]["overrides"]
    assert any(t.get("type") == "array" and t["items"] == {"type": "string"} for t in schema["anyOf"])


# --- the served path (what scripts/pipeline.sh runs) ---


def test_prefect_env_keeps_the_database_under_the_given_home(make_cfg, tmp_path):
    from bihil.serve import prefect_env

    server = make_cfg(f"pipeline.server.home={tmp_path / 'pf'}", "pipeline.server.port=4321")["pipeline"]["server"]
    env = prefect_env(server)
    assert env["PREFECT_HOME"] == str(tmp_path / "pf")
    assert env["PREFECT_API_DATABASE_CONNECTION_URL"] == f"sqlite+aiosqlite:///{tmp_path / 'pf' / 'prefect.db'}"
    assert env["PREFECT_API_URL"] == "http://127.0.0.1:4321/api"


def test_stop_ends_the_whole_process_group():
    from bihil.serve import stop

    # A parent that ignores SIGINT with a child: both must be gone afterwards.
    code = "import signal, subprocess, time; signal.signal(signal.SIGINT, signal.SIG_IGN); " \
           "subprocess.Popen(['sleep', '60']); time.sleep(60)"  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    time.sleep(1.0)
    stop(proc, timeout_s=2.0, first=signal.SIGINT)
    assert proc.poll() is not None
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fake_prefect(active: int, polled_s_ago: float | None):
    """A stand-in Prefect API on a free port: healthy, `active` running runs of the deployment, and a deployment
    whose runner last polled `polled_s_ago` seconds ago (None: never deployed here)."""
    import http.server
    import threading
    from datetime import UTC, datetime, timedelta

    class Api(http.server.BaseHTTPRequestHandler):
        def _send(self, code: int, body) -> None:
            data = json.dumps(body).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self) -> None:  # noqa: N802
            if self.path.endswith("/health"):
                self._send(200, True)
            elif self.path.endswith("/deployments/name/bihil/full-pipeline") and polled_s_ago is not None:
                when = datetime.now(UTC) - timedelta(seconds=polled_s_ago)
                self._send(200, {"last_polled": when.isoformat().replace("+00:00", "Z")})
            else:
                self._send(404, {"detail": "not found"})

        def do_POST(self) -> None:  # noqa: N802
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            wanted = body["deployments"]["name"]["any_"] == ["full-pipeline"]
            self._send(200, active if self.path.endswith("/flow_runs/count") and wanted else 0)

        def log_message(self, *args) -> None:
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Api)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


@pytest.mark.parametrize(
    ("active", "polled_s_ago", "moves"),
    [(0, None, False), (0, 3600.0, False), (1, None, True), (0, 1.0, True)],
    ids=["idle-ui-server", "stale-runner", "a-run-in-progress", "a-live-runner"],
)
def test_a_second_pipeline_gets_its_own_server_beside_a_busy_one(make_cfg, tmp_path, active, polled_s_ago, moves):
    """bihil.serve joins a server that only shows a UI, but not one that serves another pipeline (a run going
    or a runner polling): there it starts its own on the next free port, with its own database."""
    from bihil.serve import pipeline_in_use, server_for_this_run

    fake = _fake_prefect(active, polled_s_ago)
    try:
        port = fake.server_address[1]
        cfg = make_cfg(f"pipeline.server.home={tmp_path / 'pf'}", f"pipeline.server.port={port}")
        server = cfg["pipeline"]["server"]
        assert (pipeline_in_use(f"http://127.0.0.1:{port}/api", float(server["poll_s"])) is not None) == moves
        chosen = server_for_this_run(server)
    finally:
        fake.shutdown()
        fake.server_close()
    if moves:
        assert port < chosen["port"] <= port + 20 and chosen["database"] == f"prefect-{chosen['port']}.db"
    else:
        assert chosen == server


@pytest.mark.slow
def test_served_deployment_runs_and_everything_stops(tmp_path):
    """bihil.serve end to end: own server (SQLite under the given home), the served deployment, one run
    through `prefect deployment run --watch`, the summary, then server and runner gone. Every stage is
    switched off here: the stages themselves are tested above."""
    port = _free_port()
    off = [f"pipeline.stages.{s}=false" for s in pl.STAGE_NAMES]
    args = ["profile=test", f"paths.runs_dir={tmp_path / 'runs'}", f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}",
            f"pipeline.server.home={tmp_path / 'pf'}", f"pipeline.server.port={port}", "pipeline.server.poll_s=1",
            *off]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}  # not the test harness's server
    out = subprocess.run([sys.executable, "-m", "bihil.serve", *args], env=env, capture_output=True, text=True,
                         timeout=600, cwd=FLOWS.parent)  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "Flow run finished successfully" in out.stdout + out.stderr
    doc = json.loads((tmp_path / "runs" / "balls" / "pipeline" / "latest.json").read_text())
    assert doc["status"] == "completed" and set(_status(doc).values()) == {"disabled"}
    assert (tmp_path / "pf" / "prefect.db").is_file()
    from bihil.serve import healthy, port_free

    assert not healthy(f"http://127.0.0.1:{port}/api") and port_free("127.0.0.1", port)


# --- Hydra entry points ---


def test_multirun_sweeps_and_plain_path_composes_once(tmp_path):
    from bihil.cli import run_hydra_app, run_plain, wants_hydra_app

    seen = []
    assert run_plain(lambda cfg: seen.append(cfg["seed"]), ["profile=test", "seed=5"]) is None and seen == [5]
    assert not wants_hydra_app(["task=balls", "seed=1"]) and wants_hydra_app(["-m", "seed=1,2"])
    seen.clear()
    status = run_hydra_app(
        lambda cfg: seen.append((cfg["seed"], cfg["low"]["lr"])),
        ["-m", "profile=test", "seed=1,2", "low.lr=0.1", f"hydra.sweep.dir={tmp_path / 'sweep'}"],
    )
    assert status == 0 and seen == [(1, 0.1), (2, 0.1)]
    assert sorted(p.name for p in (tmp_path / "sweep").iterdir() if p.is_dir()) == ["0", "1"]


def test_pipeline_multirun_runs_one_flow_per_job(prefect_harness, tmp_path):
    from bihil.cli import run_hydra_app

    mod = _flow_module("pipeline")
    off = [f"pipeline.stages.{s}=false" for s in pl.STAGE_NAMES]
    docs = []
    status = run_hydra_app(
        lambda cfg: docs.append(mod.sweep_job(cfg)) or docs[-1],
        ["-m", "profile=test", "seed=3,4", f"paths.runs_dir={tmp_path / 'runs'}",
         f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}", f"hydra.sweep.dir={tmp_path / 'sweep'}", *off],
        mod.print_summary,
    )  # fmt: skip
    assert status == 0 and [d["status"] for d in docs] == ["completed", "completed"]
    assert [[o for o in d["overrides"] if o.startswith("seed=")] for d in docs] == [["seed=3"], ["seed=4"]]


# --- scale-out: the Dask task runner ---


@pytest.mark.slow
def test_record_maps_over_a_local_dask_cluster(prefect_harness, make_cfg):
    from prefect_dask import DaskTaskRunner

    from bihil.runners import task_runner

    cfg = make_cfg("runner.kind=dask", "runner.max_workers=2")
    runner = task_runner(cfg)
    assert isinstance(runner, DaskTaskRunner) and runner.cluster_kwargs["n_workers"] == 2
    report = _flow_module("record").run(cfg)
    assert report["episodes"] == report["recorded"] == 2
    assert [r["episode_id"] for r in report["rows"]] == ["balls_000", "balls_001"]


def test_consecutive_training_stages_group_only_with_workers(make_cfg):
    groups = _flow_module("pipeline").stage_groups
    cfg = make_cfg(*PIPELINE_OVERRIDES, "pipeline.train_workers=2")
    assert [[s.id for s in g] for g in groups(cfg, pl.plan(cfg))][4:8] == [
        ["embed"],
        ["train_high.bihil", "train_low.bihil"],
        ["select_low.bihil"],
        ["aggregate.bihil"],
    ]
    more = make_cfg(*PIPELINE_OVERRIDES, "pipeline.train_workers=2", "low.select.candidates=3")
    assert [[s.id for s in g] for g in groups(more, pl.plan(more))][5:7] == [
        ["train_high.bihil", "train_low.bihil", "train_low.bihil.candidate1", "train_low.bihil.candidate2"],
        ["select_low.bihil"],
    ]
    one = make_cfg(*PIPELINE_OVERRIDES)  # one worker: every stage on its own, in plan order
    assert [len(g) for g in groups(one, pl.plan(one))] == [1] * len(pl.plan(one))
    off = make_cfg(*PIPELINE_OVERRIDES, "pipeline.train_workers=2", "pipeline.stages.train_low=false")
    assert [[s.id for s in g] for g in groups(off, pl.plan(off))][5:7] == [["train_high.bihil"], ["train_low.bihil"]]


# --- the deployment as a Prefect user runs it: served, or from prefect.yaml on a process work pool ---


def _server_args(tmp_path: Path, port: int) -> list[str]:
    """The test profile with every stage switched off (the stages are tested above), in this test's tree."""
    off = [f"pipeline.stages.{s}=false" for s in pl.STAGE_NAMES]
    return ["profile=test", f"paths.runs_dir={tmp_path / 'runs'}", f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}",
            f"pipeline.server.home={tmp_path / 'pf'}", f"pipeline.server.port={port}", "pipeline.server.poll_s=1",
            *off]  # fmt: skip


def _prefect(env: dict[str, str], *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    prefect = str(Path(sys.executable).parent / "prefect")
    out = subprocess.run([prefect, *args], env=env, capture_output=True, text=True, timeout=timeout, cwd=FLOWS.parent)
    assert out.returncode == 0, f"prefect {' '.join(args)}: " + out.stdout[-3000:] + out.stderr[-3000:]
    return out


def _start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    with log.open("w") as f:
        cmd = [sys.executable, "-m", "bihil.serve", *args]
        return subprocess.Popen(
            cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=FLOWS.parent, start_new_session=True
        )


def _wait_for(what, timeout_s: float, proc: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + timeout_s
    while not what():
        assert proc.poll() is None, log.read_text()[-3000:]
        assert time.monotonic() < deadline, log.read_text()[-3000:]
        time.sleep(1.0)


@pytest.mark.slow
def test_served_deployment_runs_from_the_prefect_cli_in_another_terminal(tmp_path, make_cfg):
    """README's long-lived way: `bihil.serve --serve` in one terminal, `prefect deployment run
    bihil/full-pipeline --watch` with the printed PREFECT_API_URL in another."""
    from bihil.serve import prefect_env, stop

    port = _free_port()
    args = _server_args(tmp_path, port)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}  # not the test harness's server
    log = tmp_path / "serve.log"
    serving = _start([*args, "--serve"], clean, log)
    try:
        _wait_for(lambda: "is served" in log.read_text(), 600, serving, log)
        api_url = f"http://127.0.0.1:{port}/api"
        assert f"export PREFECT_API_URL={api_url}" in log.read_text()
        env = {**clean, "PREFECT_API_URL": api_url, "PREFECT_HOME": str(tmp_path / "cli")}  # a user's own CLI home
        _prefect(env, "deployment", "run", "bihil/full-pipeline", "--params", json.dumps({"overrides": args}),
                 "--watch", timeout=600)  # fmt: skip
        doc = json.loads((tmp_path / "runs" / "balls" / "pipeline" / "latest.json").read_text())
        assert doc["status"] == "completed" and doc["overrides"] == args
    finally:
        stop(serving, 30.0, signal.SIGINT)
    from bihil.serve import healthy

    assert not healthy(f"http://127.0.0.1:{port}/api")  # Ctrl-C stopped the server too
    assert prefect_env(make_cfg(*args)["pipeline"]["server"])["PREFECT_API_URL"] == api_url


@pytest.mark.slow
def test_prefect_yaml_deploys_to_a_process_pool_that_a_worker_runs(tmp_path):
    """prefect.yaml: `prefect deploy --all` registers bihil/full-pipeline for the pool `bihil-process`; a
    process worker started in the repository runs a deployment run of it."""
    import yaml

    from bihil.serve import stop

    spec = yaml.safe_load((FLOWS.parent / "prefect.yaml").read_text())
    (dep,) = spec["deployments"]
    assert (dep["name"], dep["entrypoint"]) == ("full-pipeline", "flows/pipeline.py:bihil")
    pool = dep["work_pool"]["name"]
    port = _free_port()
    args = _server_args(tmp_path, port)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    log = tmp_path / "server.log"
    server = _start([*args, "--ui"], clean, log)
    try:
        _wait_for(lambda: "Prefect UI at" in log.read_text(), 600, server, log)
        env = {**clean, "PREFECT_API_URL": f"http://127.0.0.1:{port}/api", "PREFECT_HOME": str(tmp_path / "cli")}
        _prefect(env, "work-pool", "create", pool, "--type", "process")
        _prefect(env, "--no-prompt", "deploy", "--all")
        _prefect(env, "deployment", "run", "bihil/full-pipeline", "--params", json.dumps({"overrides": args}))
        summary = tmp_path / "runs" / "balls" / "pipeline" / "latest.json"
        worker = subprocess.Popen([str(Path(sys.executable).parent / "prefect"), "worker", "start", "--pool", pool,
                                   "--run-once"], env=env, cwd=FLOWS.parent, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, start_new_session=True)  # fmt: skip
        try:
            out, _ = worker.communicate(timeout=600)
        finally:
            stop(worker, 30.0)
        assert worker.returncode == 0, out[-3000:]
        doc = json.loads(summary.read_text())
        assert doc["status"] == "completed" and doc["overrides"] == args, out[-3000:]
    finally:
        stop(server, 30.0, signal.SIGINT)  # as Ctrl-C: bihil.serve then stops the server it started
    from bihil.serve import healthy

    assert not healthy(f"http://127.0.0.1:{port}/api")
