"""The shared training loop: it learns, resumes exactly, tracks to MLflow, runs under 2-process gloo DDP."""

from __future__ import annotations

import itertools
import math
import os
import socket
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn
from torch.utils.data import TensorDataset

from bihil.config.train import ScheduleConfig
from bihil.policy.checkpoints import BEST, LAST, checkpoint_dir, load_checkpoint
from bihil.train.loop import StepBatchSampler, fit, lr_factor

SCHED = {"steps": 40, "batch_size": 8, "log_interval": 5, "val_interval": 10, "checkpoint_interval": 10}
TRAIN = {"device": "cpu", "seed": 3, "progress": False, "log_model": False}


def _data(n: int = 64, seed: int = 0) -> TensorDataset:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 4, generator=g)
    w = torch.tensor([[1.0], [-2.0], [0.5], [3.0]])
    return TensorDataset(x, x @ w + 0.01 * torch.randn(n, 1, generator=g))


def _model() -> nn.Module:
    # Dropout makes the result depend on the RNG state, so exact resume tests the RNG restore too.
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(4, 16), nn.Dropout(0.1), nn.ReLU(), nn.Linear(16, 1))


def _loss(model, batch):
    x, y = batch
    loss = nn.functional.mse_loss(model(x), y)
    return loss, {"mae": (model(x) - y).abs().mean()}


def _val_fn(data):
    x, y = data.tensors

    def val(model):
        return {"val/loss": float(nn.functional.mse_loss(model(x), y))}

    return val


def _fit(run_dir, steps=40, model=None, sched=None, loss=_loss, **train):
    model = model or _model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    res = fit(
        model,
        loss,
        _data(),
        opt,
        {**SCHED, "steps": steps, **(sched or {})},
        {**TRAIN, **train},
        run_dir,
        val_fn=_val_fn(_data(32, 1)),
    )
    return model, res


def test_loss_goes_down(tmp_path):
    _, res = _fit(tmp_path, steps=60)
    first, last = res.history[0]["train/loss"], res.history[-1]["train/loss"]
    assert last < 0.2 * first, (first, last)
    assert res.step == 60 and res.resumed_from == 0
    assert res.val_metrics["val/loss"] < 0.2 * first
    assert {"train/loss", "train/mae", "train/steps_per_s"} <= set(res.history[-1])


def test_checkpoint_round_trip_and_exact_resume(tmp_path):
    full, res_full = _fit(tmp_path / "full", steps=40)
    # The same run, killed after 20 steps, then started again with fresh objects: it must pick up at step
    # 20 and end bit-identical (data order, dropout masks and Adam moments all restored).
    _fit(tmp_path / "cut", steps=20)
    state = load_checkpoint(checkpoint_dir(tmp_path / "cut") / LAST)
    assert state["step"] == 20
    resumed, res = _fit(tmp_path / "cut", steps=40)
    assert res.resumed_from == 20 and res.step == 40
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    # Round trip: the saved weights load into a fresh model and give the same outputs.
    state = load_checkpoint(checkpoint_dir(tmp_path / "cut") / LAST)
    fresh = _model()
    fresh.load_state_dict(state["model"])
    x = _data().tensors[0]
    full.eval(), fresh.eval()
    assert torch.equal(full(x), fresh(x))
    assert (checkpoint_dir(tmp_path / "full") / BEST).exists()
    assert res_full.best_val is not None and res_full.best_val <= res_full.val_metrics["val/loss"] + 1e-12
    # keep_checkpoints=2: only the newest step files remain.
    assert sorted(p.name for p in checkpoint_dir(tmp_path / "full").glob("step_*.pt")) == [
        "step_00000030.pt",
        "step_00000040.pt",
    ]


def test_lr_schedule_warmup_and_cosine():
    sched = ScheduleConfig(steps=111, warmup_steps=10, lr_decay="cosine", min_lr_ratio=0.1)
    f = [lr_factor(s, sched) for s in range(111)]
    assert f[0] == pytest.approx(0.1) and f[4] == pytest.approx(0.5) and f[9] == pytest.approx(1.0)
    assert f[10] == pytest.approx(1.0) and f[-1] == pytest.approx(0.1)
    assert f[60] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))  # the cosine's middle
    assert all(a >= b for a, b in itertools.pairwise(f[10:]))  # it only decays after the warm-up
    assert {lr_factor(s, ScheduleConfig(steps=50)) for s in range(50)} == {1.0}
    with pytest.raises(ValueError, match="lr_decay"):
        lr_factor(0, ScheduleConfig(lr_decay="linear"))


def test_cosine_schedule_resumes_on_the_same_curve(tmp_path):
    sched = {"warmup_steps": 5, "lr_decay": "cosine", "min_lr_ratio": 0.0}
    full, res_full = _fit(tmp_path / "full", steps=40, sched=sched)
    calls = itertools.count(1)

    def dies_at_step_21(model, batch):  # the 40-step run killed after its step-20 checkpoint
        if next(calls) == 21:
            raise KeyboardInterrupt
        return _loss(model, batch)

    with pytest.raises(KeyboardInterrupt):
        _fit(tmp_path / "cut", steps=40, sched=sched, loss=dies_at_step_21)
    resumed, res = _fit(tmp_path / "cut", steps=40, sched=sched)
    assert res.resumed_from == 20
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    lrs = [h["train/lr"] for h in res_full.history]
    assert lrs[0] == pytest.approx(1e-2 * lr_factor(4, ScheduleConfig(steps=40, **sched)))
    assert lrs[-1] == pytest.approx(0.0, abs=1e-12)  # cosine to min_lr_ratio 0 at the last step


def test_resume_off_starts_again(tmp_path):
    _fit(tmp_path, steps=10)
    _, res = _fit(tmp_path, steps=10, resume=False)
    assert res.resumed_from == 0


def test_bad_checkpoint_names_the_file(tmp_path):
    path = checkpoint_dir(tmp_path) / LAST
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(RuntimeError, match="last.pt"):
        _fit(tmp_path, steps=10)


def test_step_sampler_skips_to_the_step():
    full = list(itertools.islice(StepBatchSampler(20, 4, seed=1, rank=0, world_size=1), 12))
    late = list(itertools.islice(StepBatchSampler(20, 4, seed=1, rank=0, world_size=1, start_step=7), 5))
    assert late == full[7:]
    assert sorted(sum(full[:5], [])) == list(range(20))  # one epoch covers the data once
    with pytest.raises(ValueError, match="batch_size"):
        StepBatchSampler(3, 4, seed=0, rank=0, world_size=1)


def test_nan_loss_is_an_error(tmp_path):
    model = _model()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)

    def bad(model, batch):
        return model(batch[0]).sum() * float("nan"), {}

    with pytest.raises(FloatingPointError, match="step 0"):
        fit(model, bad, _data(), opt, SCHED, TRAIN, tmp_path)


def test_mlflow_params_metrics_and_model(tmp_path, make_cfg):
    import mlflow

    from bihil.tracking import start_run

    cfg = make_cfg()
    model = _model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    example = (_data().tensors[0][:2],)
    with start_run(cfg, "loop-test", tags={"variant": "unit"}, run_dir=tmp_path) as run:
        res = fit(
            model, _loss, _data(), opt, SCHED, {**TRAIN, "log_model": True}, tmp_path,
            val_fn=_val_fn(_data(32, 1)), export=lambda m: (m, example),
        )  # fmt: skip
    client = mlflow.tracking.MlflowClient()
    got = client.get_run(run.info.run_id)
    assert got.data.params["fit.steps"] == "40" and got.data.params["train.device"] == "auto"
    assert got.data.params["task.name"] == "balls" and got.data.tags["variant"] == "unit"
    history = client.get_metric_history(run.info.run_id, "train/loss")
    assert [m.step for m in history] == list(range(5, 41, 5))
    assert len(client.get_metric_history(run.info.run_id, "val/loss")) == 4
    loaded = mlflow.pytorch.load_model(res.model_uri)
    model.eval()
    x = _data().tensors[0][:5]
    assert torch.allclose(loaded(x), model(x), atol=1e-6)
    # The run directory remembers the run: a resumed training continues it rather than starting another.
    with start_run(cfg, "loop-test", run_dir=tmp_path) as again:
        assert again.info.run_id == run.info.run_id
    # Served elsewhere, still the same run; a changed training setting is refused.
    moved = {**cfg, "pipeline": {**cfg["pipeline"], "server": {**cfg["pipeline"]["server"], "port": 4211}}}
    with start_run(moved, "loop-test", run_dir=tmp_path) as again:
        assert again.info.run_id == run.info.run_id
    params = client.get_run(run.info.run_id).data.params
    assert not any(k.startswith("pipeline.server.") for k in params)  # bihil.config.runtime.NEUTRAL_KEYS
    assert "train.resume" not in params and "train.progress" not in params
    changed = {**cfg, "low": {**cfg["low"], "hidden_dim": cfg["low"]["hidden_dim"] + 1}}
    with pytest.raises(mlflow.exceptions.MlflowException, match="low.hidden_dim"):
        with start_run(changed, "loop-test", run_dir=tmp_path):
            pass


def test_tracking_uri_is_absolute(make_cfg):
    from bihil.paths import PROJECT_ROOT
    from bihil.tracking import experiment_name, tracking_uri

    cfg = make_cfg()
    assert tracking_uri({"mlflow": {"tracking_uri": ""}}) == f"sqlite:///{PROJECT_ROOT / 'mlflow.db'}"
    assert tracking_uri({"mlflow": {"tracking_uri": "sqlite:///x/m.db"}}) == f"sqlite:///{PROJECT_ROOT}/x/m.db"
    assert tracking_uri(cfg) == cfg["mlflow"]["tracking_uri"]
    assert experiment_name(cfg) == "bihil-balls"


def _setup_worker(uri: str, barrier: Any, out: Any) -> None:
    from bihil.tracking import setup

    barrier.wait()  # every process touches the new store at once
    out.put(setup({"mlflow": {"tracking_uri": uri, "experiment_prefix": "bihil"}, "task": {"name": "balls"}}))


def test_processes_that_open_a_new_sqlite_store_together_share_it(tmp_path):
    """Two trainings started together on one new sqlite store: MLflow creates its tables on the first touch and
    one of two unlocked processes fails with "table ... already exists"; `setup` takes them one at a time."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    uri, n = f"sqlite:///{tmp_path / 'mlflow.db'}", 3
    barrier, out = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_setup_worker, args=(uri, barrier, out)) for _ in range(n)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0] * n
    ids = {out.get(timeout=5) for _ in range(n)}
    assert len(ids) == 1  # one experiment, made once


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(
        {"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank), "MASTER_ADDR": "127.0.0.1"}
    )
    os.environ["MASTER_PORT"] = str(port)
    torch.set_num_threads(1)
    model, res = _fit(Path(out) / "run", steps=30)
    torch.save(
        {"state": model.state_dict(), "history": [h["train/loss"] for h in res.history]},
        Path(out) / f"r{rank}.pt",
    )


def test_ddp_two_process_gloo(tmp_path):
    import torch.multiprocessing as mp

    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "r0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "r1.pt", weights_only=True)
    # DDP averages gradients, so both replicas end with the same weights; only rank 0 checkpoints.
    for a, b in zip(r0["state"].values(), r1["state"].values(), strict=True):
        assert torch.allclose(a, b)
    assert r0["history"] and not r1["history"]
    assert r0["history"][-1] < 0.5 * r0["history"][0]
    assert load_checkpoint(checkpoint_dir(tmp_path / "run") / LAST)["step"] == 30


def test_failed_model_logging_keeps_the_run(tmp_path, make_cfg):
    import mlflow

    from bihil.tracking import start_run

    def broken_export(model):
        raise RuntimeError("cannot trace this")

    model = _model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    with start_run(make_cfg(), "loop-export-fails") as run:
        res = fit(
            model, _loss, _data(), opt, {**SCHED, "steps": 10}, {**TRAIN, "log_model": True}, tmp_path,
            export=broken_export,
        )  # fmt: skip
    assert res.model_uri is None and res.last_checkpoint.exists()
    tags = mlflow.tracking.MlflowClient().get_run(run.info.run_id).data.tags
    assert "cannot trace this" in tags["model_log_error"]


def test_only_rank_zero_tracks(make_cfg, monkeypatch):
    import mlflow

    from bihil.tracking import start_run

    monkeypatch.setenv("RANK", "1")
    with start_run(make_cfg(), "not-rank-0") as run:
        assert run is None and mlflow.active_run() is None


def test_a_stop_flag_set_from_another_thread_ends_training_without_another_checkpoint(tmp_path):
    """bihil/stop.py: the flag `bihil.interrupt` sets on a signal stops a training loop that runs in a thread
    the signal does not reach, and from then on no checkpoint is written, so the stop message names the last."""
    import threading

    from bihil import stop

    seen: dict[str, object] = {}
    ckpts = checkpoint_dir(tmp_path)

    def loss(model, batch):
        # the stop begins in the step after the checkpoint at step 10 (the next is due at step 20)
        if len(list(ckpts.glob("step_*.pt"))) == 1 and "stopped" not in seen:
            seen["stopped"] = True
            t = threading.Thread(target=stop.request_stop)
            t.start()
            t.join()
        return _loss(model, batch)

    def run():
        try:
            _fit(tmp_path, steps=40, loss=loss, keep_checkpoints=5)
        except BaseException as err:  # noqa: BLE001 - what the thread ended with is the test
            seen["err"] = err

    try:
        worker = threading.Thread(target=run)
        worker.start()
        worker.join(timeout=60)
        assert not worker.is_alive()
        assert isinstance(seen.get("err"), stop.StopRequested), seen
        assert load_checkpoint(ckpts / LAST)["step"] == 10  # the one written before the stop, and no later one
        assert sorted(p.name for p in ckpts.glob("step_*.pt")) == ["step_00000010.pt"]
    finally:
        stop.clear()
    _, res = _fit(tmp_path, steps=40)  # cleared: the same run resumes from step 10 and finishes
    assert res.resumed_from == 10 and res.step == 40
