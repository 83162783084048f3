"""Same command, same models: a training stage run by the pipeline's worker and the same stage run on its own
(`flows/train.py`) train bit-identical weights, at the thread count the config fixes."""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import pytest
import torch

from bihil.paths import PROJECT_ROOT

VARIANT = "bi_act"  # no instruction: the synthetic dataset needs no embedding cache


def _overrides(data_dirs: dict[str, str], runs_dir: Path | str, num_threads: int) -> list[str]:
    over = {**data_dirs, "paths.runs_dir": str(runs_dir)}
    return [
        "profile=test",
        *(f"{k}={v}" for k, v in over.items()),
        f"train.num_threads={num_threads}",
        "train.device=cpu",
        "train.progress=false",
        "train.log_model=false",
        f"low.variant={VARIANT}",
    ]


def _weights(runs_dir: Path) -> dict[str, torch.Tensor]:
    from bihil.policy.low_level import load_policy

    return load_policy(runs_dir / "balls" / "low" / VARIANT / "policy.pt").state_dict()


def _training_runs(cfg: dict) -> list:
    import mlflow

    from bihil import tracking

    tracking.setup(cfg)
    return mlflow.search_runs(
        experiment_names=[tracking.experiment_name(cfg)],
        filter_string=f"params.`low.variant_used` = '{VARIANT}'",
        output_format="list",
    )


def test_threads_resolve_from_the_config_only(monkeypatch):
    from bihil.config.train import TrainConfig
    from bihil.stage_workers import threads_per_worker
    from bihil.train import loop

    assert TrainConfig().num_threads > 0  # the default is a fixed count, not the machine's cores
    monkeypatch.setattr(loop, "available_cores", lambda: 8)
    cfg = {"train": {"num_threads": 3}}
    assert loop.resolve_num_threads(3) == 3 == threads_per_worker(cfg, 2) == threads_per_worker(cfg, 1)
    assert loop.resolve_num_threads(0) == 8  # 0 is the machine's: all cores alone, shared out in the workers
    assert threads_per_worker({"train": {"num_threads": 0}}, 3) == 2
    with pytest.raises(ValueError, match="train.num_threads=-1"):
        loop.resolve_num_threads(-1)


def test_fit_sets_its_thread_count_whatever_the_process_had(tmp_path):
    """A count left in the process (the evaluation's eval.torch_threads, an earlier training) does not
    decide the weights: fit sets the config's and gives the process its own back afterwards."""
    from torch.utils.data import TensorDataset

    from bihil.train.loop import fit

    seen = []

    def loss_fn(model, batch):
        seen.append(torch.get_num_threads())
        x, y = batch
        return torch.nn.functional.mse_loss(model(x), y), {}

    before = torch.get_num_threads()
    want = before + 1
    model = torch.nn.Linear(2, 1)
    data = TensorDataset(torch.randn(8, 2), torch.randn(8, 1))
    sched = {"steps": 2, "batch_size": 4, "log_interval": 1, "val_interval": 0, "checkpoint_interval": 0}
    train = {"device": "cpu", "num_threads": want, "seed": 0, "progress": False, "log_model": False}
    fit(model, loss_fn, data, torch.optim.SGD(model.parameters(), lr=0.1), sched, train, tmp_path)
    assert seen == [want, want]
    assert torch.get_num_threads() == before


@pytest.mark.slow
def test_pipeline_worker_and_standalone_flow_train_the_same_weights(data_dirs, tmp_path, prefect_harness):
    """The pipeline's entry (a spawned stage worker, threads from `threads_per_worker` for 2 workers) and the
    stage's own command line (`flows/train.py low`, a process of its own, started in another directory), each
    in a fresh process, with the default thread count: the same weights to the bit, and the same thread
    count in MLflow. (With train.num_threads=0 on 2 cores the worker trains on 1 thread, the stage alone on
    2: other weights.)"""
    from prefect.settings import PREFECT_API_URL

    from bihil import pipeline as pl
    from bihil.config import compose_config, to_dict
    from bihil.config.train import TrainConfig
    from bihil.data.low_level_synthetic import write_synthetic
    from bihil.stage_workers import run_training_stage, threads_per_worker

    write_synthetic(Path(data_dirs["paths.processed_dir"]) / "balls", n_episodes=3, duration_s=0.6, n_copies=2)
    threads = TrainConfig().num_threads  # the default, not the test profile's
    runs_a, runs_b = tmp_path / "runs_pipeline", tmp_path / "runs_alone"

    cfg = to_dict(compose_config(_overrides(data_dirs, runs_a, threads)))
    stage = next(s for s in pl.plan(cfg) if s.name == "train_low" and s.variant == VARIANT)
    stage_cfg = pl.variant_config(cfg, stage)
    stage_cfg["train"] = {**stage_cfg["train"], "num_threads": threads_per_worker(cfg, 2)}  # as flows/pipeline.py
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        res = pool.submit(run_training_stage, stage.name, stage.variant, stage_cfg, None, f"stage {stage.id}", {})
        worker = res.result(timeout=600)

    env = {**os.environ, "PREFECT_API_URL": str(PREFECT_API_URL.value())}  # the session's test server
    # Run from another directory with a relative runs dir: the outputs land under that directory.
    flow = str(PROJECT_ROOT / "flows" / "train.py")
    cmd = [sys.executable, flow, "low", *_overrides(data_dirs, runs_b.name, threads)]
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]

    a, b = _weights(runs_a), _weights(runs_b)
    assert a.keys() == b.keys()
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, f"weights differ between the pipeline's worker and the stage alone: {differ[:5]}"

    # Both trainings say in MLflow which thread count they ran with: the config's.
    runs = _training_runs(cfg)
    assert len(runs) == 2 and worker["report"]["mlflow_run_id"] in {r.info.run_id for r in runs}
    assert {r.data.params["fit.num_threads"] for r in runs} == {str(threads)}
