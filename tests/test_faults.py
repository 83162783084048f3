"""Fault injection: hostile or clumsy input and interruptions, most of them through the stage commands as a
user runs them (subprocesses on the `test` profile, sharing the session's Prefect test server).

Each case records whether it was caught with a clear message (exit status and one error line that names
the file or key) and whether data was lost (a dataset, a recording or a checkpoint that was there before is
gone or changed, or something half-written sits under a final name). `test_tally` checks the count: every
case tried, every one caught, no data lost."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from bihil.data.layout import DatasetLayout
from bihil.paths import PROJECT_ROOT

# One xdist worker for the whole file (scripts/test.sh runs `-n`): test_tally reads what every case before it
# wrote into TALLY, in this process.
pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.xdist_group("tests/test_faults.py")]

CASES = (
    "mistyped raw folder", "empty raw folder", "truncated MCAP", "corrupted MCAP", "renamed MCAP",
    "annotate after a failed conversion", "NaN time in a Label Studio export", "unknown Label Studio label key",
    "negative n_episodes", "unknown config key", "killed write", "Ctrl-C during convert",
    "Ctrl-C during train", "SIGTERM during train", "Ctrl-C during record", "no-op training rerun",
    "two augment runs at once",
)  # fmt: skip
TALLY: dict[str, dict[str, bool]] = {}
STOP_WITHIN_S = 15.0  # "a few seconds" (runner.stop_grace_s = 5 s), with room for a loaded 2-core machine
START_TIMEOUT_S = 300.0  # a subprocess's imports and first flow run on a loaded machine
EPISODE_S = 0.3  # synthetic recordings: 300 joint samples, 30 frames per camera


def tally(case: str, caught: bool, data_lost: bool, detail: str = "") -> None:
    assert case in CASES
    TALLY[case] = {"caught": caught, "data_lost": data_lost}
    assert caught, f"{case}: not caught with a clear message {detail}"
    assert not data_lost, f"{case}: data lost {detail}"


# --- helpers ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def api_env(prefect_harness) -> dict[str, str]:
    """The environment of a stage subprocess: this session's Prefect test server (no temporary server of
    its own to start), this checkout on the path, quiet progress bars."""
    from prefect.settings import PREFECT_API_URL

    return {
        **os.environ,
        "PREFECT_API_URL": str(PREFECT_API_URL.value()),
        "PYTHONPATH": str(PROJECT_ROOT),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }


def overrides(tmp: Path, *extra: str) -> list[str]:
    return [
        "profile=test", "task=balls", f"paths.raw_dir={tmp / 'raw'}", f"paths.processed_dir={tmp / 'processed'}",
        f"paths.runs_dir={tmp / 'runs'}", f"mlflow.tracking_uri=sqlite:///{tmp / 'mlflow.db'}", "train.progress=false",
        *extra,
    ]  # fmt: skip


def run_stage(env: dict[str, str], flow: str, args: list[str], timeout: float = START_TIMEOUT_S):
    return subprocess.run(
        [sys.executable, str(PROJECT_ROOT / "flows" / f"{flow}.py"), *args],
        env=env, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def start_stage(env: dict[str, str], flow: str, args: list[str], log: Path) -> subprocess.Popen:
    """A stage in a session of its own: its process group is what a terminal's foreground group is."""
    with log.open("w") as out:
        return subprocess.Popen(
            [sys.executable, str(PROJECT_ROOT / "flows" / f"{flow}.py"), *args],
            env=env, cwd=PROJECT_ROOT, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip


def wait_for(what, proc: subprocess.Popen, log: Path, timeout: float = START_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while not what():
        if proc.poll() is not None:
            pytest.fail(f"the stage ended ({proc.returncode}) before the fault could be injected:\n{log.read_text()}")
        if time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"timed out waiting to inject the fault:\n{log.read_text()}")
        time.sleep(0.2)


def interrupt(proc: subprocess.Popen, sig: int, group: bool) -> tuple[int, float]:
    """Send `sig` (to the whole group: a terminal's Ctrl-C; else to the stage's process alone, as `kill`
    does); its exit status and how long it took to end."""
    t0 = time.monotonic()
    (os.killpg if group else os.kill)(proc.pid, sig)
    try:
        code = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"the stage did not stop within 60 s of {signal.Signals(sig).name}")
    return code, time.monotonic() - t0


def group_gone(pid: int) -> bool:
    try:
        os.killpg(pid, 0)
    except ProcessLookupError:
        return True
    return False


def temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob(".*.tmp")] if root.exists() else []


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def write_recordings(raw: Path, n: int, duration_s: float = EPISODE_S, subtasks=None) -> list[Path]:
    """Synthetic MCAP recordings (and, with `subtasks`, an annotation CSV each that covers the episode)."""
    from bihil.data.annotations import write_csv
    from bihil.record.synthetic import synthetic_recording
    from bihil.record.writer import write_episode_mcap

    raw.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        ep = f"balls_{i:03d}"
        write_episode_mcap(raw / f"{ep}.mcap", synthetic_recording(ep, duration_s=duration_s, seed=i))
        paths.append(raw / f"{ep}.mcap")
        if subtasks:
            edges = [duration_s * k / len(subtasks) for k in range(len(subtasks) + 1)]
            spans = [(edges[k], edges[k + 1], s["instruction"]) for k, s in enumerate(subtasks)]
            write_csv(raw / f"{ep}.annotations.csv", ep, spans)
    return paths


def one_error_line(stderr: str, *needles: str) -> bool:
    """Our error: one `<stage>: error: ...` line holding every needle, no traceback."""
    lines = [line for line in stderr.splitlines() if ": error: " in line]
    return len(lines) == 1 and all(n in lines[0] for n in needles) and "Traceback" not in stderr


@pytest.fixture
def converted(tmp_path, make_cfg):
    """Three converted synthetic episodes (with annotation CSVs) in a per-test tree; the config."""
    from bihil.data.convert import convert_dataset

    cfg = make_cfg()
    cfg["paths"] = {**cfg["paths"], "raw_dir": str(tmp_path / "raw"), "processed_dir": str(tmp_path / "processed")}
    layout = DatasetLayout.from_config(cfg)
    write_recordings(layout.raw_dir, 3, subtasks=cfg["task"]["subtasks"])
    assert not convert_dataset(cfg).failed
    return cfg, layout


# --- bad input ---------------------------------------------------------------------------------------------


def test_mistyped_and_empty_raw_folders_destroy_nothing(api_env, converted, tmp_path):
    cfg, layout = converted
    before = snapshot(layout.processed_dir)
    typo = run_stage(api_env, "convert", overrides(tmp_path, f"paths.raw_dir={tmp_path / 'rawz'}"))
    caught = typo.returncode == 1 and one_error_line(typo.stderr, str(tmp_path / "rawz" / "balls"), "does not exist")
    tally("mistyped raw folder", caught, snapshot(layout.processed_dir) != before)
    (tmp_path / "empty" / "balls").mkdir(parents=True)
    empty = run_stage(api_env, "convert", overrides(tmp_path, f"paths.raw_dir={tmp_path / 'empty'}"))
    caught = empty.returncode == 1 and one_error_line(empty.stderr, "no recordings (*.mcap)", "allow_prune_all")
    tally("empty raw folder", caught, snapshot(layout.processed_dir) != before)


def test_truncated_corrupted_and_renamed_recordings_are_named(api_env, converted, tmp_path):
    from bihil.data.episodes import read_episodes

    cfg, layout = converted
    before = {ep: layout.joints_path(ep).read_bytes() for ep in ("balls_000", "balls_001", "balls_002")}
    extra = write_recordings(tmp_path / "more", 6)
    truncated, corrupted, renamed = layout.raw_dir / "balls_003.mcap", layout.raw_dir / "balls_004.mcap", None
    truncated.write_bytes(extra[3].read_bytes()[:-5000])
    data = bytearray(extra[4].read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)  # zeros in the middle of a chunk
    corrupted.write_bytes(bytes(data))
    renamed = layout.raw_dir / "balls_009.mcap"  # balls_005's recording under another episode's name
    renamed.write_bytes(extra[5].read_bytes())
    res = run_stage(api_env, "convert", overrides(tmp_path))
    failed = dict(re.findall(r"^FAILED (\S+): (.*)$", res.stderr, re.M))
    episodes = read_episodes(layout.episodes_path)
    lost = any(layout.joints_path(ep).read_bytes() != b for ep, b in before.items()) or set(episodes) != set(before)
    tally("truncated MCAP", res.returncode == 1 and str(truncated) in failed.get(truncated.name, ""), lost)
    tally("corrupted MCAP", res.returncode == 1 and str(corrupted) in failed.get(corrupted.name, ""), lost)
    tally("renamed MCAP", "does not match the file name" in failed.get(renamed.name, ""), lost)
    # the annotate stage then says which episode failed to convert and why, not "did you mean balls_000?"
    # (an annotation CSV for each: the one beside the truncated recording names its episode)
    from bihil.data.annotations import write_csv

    edges = [EPISODE_S * k / 12 for k in range(13)]
    write_csv(
        layout.raw_dir / "balls_003.annotations.csv", "balls_003",
        [(edges[k], edges[k + 1], s["instruction"]) for k, s in enumerate(cfg["task"]["subtasks"])],
    )  # fmt: skip
    res = run_stage(api_env, "annotate", overrides(tmp_path, "data.annotate.sources=['balls_00?.annotations.csv']"))
    caught = (
        res.returncode == 1
        and "episode balls_003 is not in" in res.stderr
        and "its recording failed to convert" in res.stderr
        and "truncated" in res.stderr
        and "did you mean" not in res.stderr
        and "Traceback" not in res.stderr
    )
    tally("annotate after a failed conversion", caught, lost)


def test_label_studio_exports_with_bad_values_are_named(converted, tmp_path):
    from bihil.data.annotations import AnnotationError, import_annotations
    from bihil.data.episodes import read_episodes

    cfg, layout = converted
    episodes = read_episodes(layout.episodes_path)
    subtasks = cfg["task"]["subtasks"]
    edges = [EPISODE_S * k / len(subtasks) for k in range(len(subtasks) + 1)]

    def export(region_value) -> Path:
        result = [
            {"value": {"start": edges[k], "end": edges[k + 1], "labels": [s["instruction"]]}, "type": "labels"}
            for k, s in enumerate(subtasks)
        ]
        result[2]["value"] = region_value(result[2]["value"])
        path = tmp_path / "export.json"
        path.write_text(json.dumps([{"data": {"episode": "balls_000"}, "annotations": [{"result": result}]}]))
        return path

    acfg = {**cfg["data"]["annotate"], "require_every_episode": False}
    for case, edit, needle in (
        ("NaN time in a Label Studio export", lambda v: {**v, "end": float("nan")}, "must be finite"),
        ("unknown Label Studio label key", lambda v: {"start": v["start"], "end": v["end"], "label": v["labels"]},
         "no 'timelinelabels'"),
    ):  # fmt: skip
        path = export(edit)
        with pytest.raises(AnnotationError) as err:
            import_annotations([path], subtasks, episodes, acfg)
        problems = [str(p) for p in err.value.problems]
        tally(case, len(problems) == 1 and problems[0].startswith(f"{path}:") and needle in problems[0], False)


def test_bad_config_values_are_one_line(api_env, tmp_path):
    res = run_stage(api_env, "record", overrides(tmp_path, "n_episodes=-1"))
    tally(
        "negative n_episodes",
        res.returncode == 1 and one_error_line(res.stderr, "n_episodes=-1 (it must be at least 1)"),
        (tmp_path / "raw").exists(),
    )
    res = run_stage(api_env, "convert", overrides(tmp_path, "convert.not_a_key=1"))
    caught = res.returncode == 1 and one_error_line(res.stderr, "bad config", "not_a_key")
    tally("unknown config key", caught and len(res.stderr.splitlines()) <= 3, False)


def test_a_killed_write_leaves_no_final_file_and_its_temporary_is_removed(tmp_path):
    from bihil.atomic import atomic_write_text

    target = tmp_path / "table.parquet"
    writer = subprocess.Popen(
        [sys.executable, "-c", (
            "import sys, time\nfrom bihil.atomic import atomic_path\n"
            f"with atomic_path({str(target)!r}) as tmp:\n"
            "    tmp.write_bytes(b'x' * 100000); print('writing', flush=True); time.sleep(120)\n"
        )],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(PROJECT_ROOT)},
    )  # fmt: skip
    assert writer.stdout.readline().strip() == "writing"
    writer.kill()  # SIGKILL: no cleanup runs
    writer.wait()
    left = temporaries(tmp_path)
    assert len(left) == 1 and not target.exists()  # half a file, but only under its temporary name
    atomic_write_text(target, "complete")  # a later write of the same file
    tally("killed write", target.read_text() == "complete" and not temporaries(tmp_path), False)


# --- interruptions -----------------------------------------------------------------------------------------


def test_ctrl_c_during_convert_stops_reports_and_the_rerun_takes_over(api_env, tmp_path):
    from bihil.data.episodes import read_episodes

    layout = DatasetLayout(
        task="balls", raw_dir=tmp_path / "raw" / "balls", processed_dir=tmp_path / "processed" / "balls"
    )
    # The interrupt must land mid-conversion; with 6 recordings it once did not (quiet machine, 2026-12-24).
    n = 12
    write_recordings(layout.raw_dir, n, duration_s=3.0)
    log = tmp_path / "convert.log"
    proc = start_stage(api_env, "convert", overrides(tmp_path, "runner.kind=sequential"), log)
    wait_for(lambda: list(layout.joints_dir.glob("*.parquet")), proc, log)
    code, took = interrupt(proc, signal.SIGINT, group=True)
    text = log.read_text()
    done = re.search(rf"Converted (\d+) of {n} recordings", text)
    gone = group_gone(proc.pid)
    caught = code == 130 and took < STOP_WITHIN_S and done is not None and gone
    kept = sorted(p.stem for p in layout.joints_dir.glob("*.parquet"))
    # under a final name only complete tables (a write cut off leaves at most a temporary, removed next run)
    complete = all(pq.read_metadata(p).num_rows > 0 for p in layout.processed_dir.rglob("*.parquet"))
    res = run_stage(api_env, "convert", overrides(tmp_path, "runner.kind=sequential"))
    episodes = read_episodes(layout.episodes_path)
    resumed = res.returncode == 0 and len(episodes) == n and f"converted {n - len(kept)}," in res.stdout
    lost = not complete or bool(temporaries(layout.processed_dir)) or len(kept) < int(done[1] if done else 0)
    why = (
        f"(exit {code} after {took:.1f} s, report {done[0] if done else None!r}, group gone {gone}; "
        f"rerun exit {res.returncode}, {len(episodes)} episodes, {len(kept)} kept before it)"
    )
    tally("Ctrl-C during convert", caught and resumed, lost, why)


@pytest.fixture
def training_data(tmp_path) -> Path:
    from bihil.data.low_level_synthetic import write_synthetic

    write_synthetic(tmp_path / "processed" / "balls", n_episodes=3, duration_s=0.6, n_copies=2)
    return tmp_path / "runs" / "balls" / "low" / "bi_act" / "checkpoints"


def _steps(ckpts: Path) -> list[int]:
    return sorted(int(p.stem.removeprefix("step_")) for p in ckpts.glob("step_*.pt"))


def test_ctrl_c_and_sigterm_during_train_stop_and_training_resumes(api_env, tmp_path, training_data):
    import mlflow

    from bihil.tracking import RUN_ID_FILE
    from bihil.train.loop import load_checkpoint

    ckpts = training_data
    args = overrides(tmp_path, "low.variant=bi_act", "low.schedule.steps=1000", "low.schedule.checkpoint_interval=2")
    log = tmp_path / "train.log"
    proc = start_stage(api_env, "train", ["low", *args], log)
    wait_for(lambda: _steps(ckpts) and _steps(ckpts)[-1] >= 4, proc, log)
    code, took = interrupt(proc, signal.SIGINT, group=True)
    said = re.search(r"low/bi_act: last checkpoint at step (\d+) of 1000", log.read_text())
    first = load_checkpoint(ckpts / "last.pt")["step"]
    gone = group_gone(proc.pid)
    # The message names the step in last.pt, where the rerun resumes. A stop can fall between writing last.pt and
    # its step_XXXXXXXX.pt copy, and when the message read the step files 2 to 3 runs in 5 said step 4 with step 6
    # in last.pt.
    said_ok = said is not None and int(said[1]) == first
    caught = code == 130 and took < STOP_WITHIN_S and said_ok and gone
    detail = f"(exit {code} after {took:.1f} s; said step {said and said[1]}; last.pt step {first}; group gone {gone})"
    tally("Ctrl-C during train", caught, bool(temporaries(ckpts)) or first < 4, detail)

    # SIGTERM to the stage's process alone (as `kill` sends it): the same; and the rerun resumed, as the
    # first checkpoint it wrote is past the one the first run stopped at
    proc = start_stage(api_env, "train", ["low", *args], log)
    log_interval = 4  # the test profile's low.schedule.log_interval: a loss logged past the first run's stop
    wait_for(lambda: _steps(ckpts)[-1] >= first + log_interval, proc, log)
    code, took = interrupt(proc, signal.SIGTERM, group=False)
    second = load_checkpoint(ckpts / "last.pt")["step"]
    said2 = re.findall(r"low/bi_act: last checkpoint at step (\d+) of 1000", log.read_text())
    said2_ok = bool(said2) and int(said2[-1]) == second
    caught = code == 143 and took < STOP_WITHIN_S and said2_ok
    # resumed, not started again: in the run's loss history (one MLflow run, continued) no step up to the
    # first run's last checkpoint shows twice (a step after it may: logged, then cut off before its checkpoint)
    client = mlflow.tracking.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    run_id = (ckpts.parent / RUN_ID_FILE).read_text().strip()
    steps = [m.step for m in client.get_metric_history(run_id, "train/loss")]
    resumed = all(steps.count(s) == 1 for s in steps if s <= first) and max(steps) > first
    lost = bool(temporaries(ckpts)) or second <= first
    detail = f"(exit {code} after {took:.1f} s, loss logged at steps {steps}, first run at {first}):\n{log.read_text()}"
    tally("SIGTERM during train", caught and resumed and group_gone(proc.pid), lost, detail)


def test_ctrl_c_during_record_leaves_no_partial_recording(api_env, tmp_path):
    raw = tmp_path / "raw" / "balls"
    log = tmp_path / "record.log"
    # A slow hand (a tenth of the speed) so the episode is still being simulated when the signal comes: at full speed
    # the test profile's episode was recorded within the 2 s on a fast CPU (AMD EPYC, 2026-12-24).
    slow = overrides(tmp_path, "n_episodes=1", "runner.kind=sequential", "sim.operator.speed=0.1")
    proc = start_stage(api_env, "record", slow, log)
    wait_for(lambda: "Beginning flow run" in log.read_text(), proc, log)
    time.sleep(2.0)  # simulating the first episode
    code, took = interrupt(proc, signal.SIGINT, group=True)
    text = log.read_text()
    caught = code == 130 and took < STOP_WITHIN_S and "Recorded 0 of 1 episodes; not recorded: balls_000" in text
    lost = bool(temporaries(raw)) or (raw.exists() and any(raw.glob("*.mcap")))
    tally("Ctrl-C during record", caught and group_gone(proc.pid), lost)


# --- reruns and concurrency --------------------------------------------------------------------------------


def test_a_no_op_training_rerun_logs_nothing_new_to_mlflow(make_cfg, tmp_path):
    import mlflow

    from bihil.data.low_level_synthetic import write_synthetic
    from bihil.train.low_level import train_low_level

    cfg = make_cfg("train.progress=false", "low.schedule.steps=4", "low.schedule.val_interval=4")
    write_synthetic(Path(cfg["paths"]["processed_dir"]) / "balls", n_episodes=3, duration_s=0.6, n_copies=2)
    first = train_low_level(cfg, "bi_act", track=True)
    client = mlflow.tracking.MlflowClient()
    exp = client.get_run(first.run_id).info.experiment_id
    artifacts = Path(cfg["mlflow"]["tracking_uri"].removeprefix("sqlite:///")).parent / "mlartifacts"

    def state():
        run = client.get_run(first.run_id)
        history = {k: len(client.get_metric_history(first.run_id, k)) for k in run.data.metrics}
        files = sorted(str(p.relative_to(artifacts)) for p in artifacts.rglob("*") if p.is_file())
        return len(client.search_logged_models(experiment_ids=[exp])), history, files

    before = state()
    again = train_low_level(cfg, "bi_act", track=True)  # finished: nothing to train
    after = state()
    caught = again.run_id == first.run_id and again.fit.model_uri == first.fit.model_uri and after == before
    tally("no-op training rerun", caught and again.fit.nothing_new, before[0] != 1)


def test_two_augment_runs_at_once_do_not_interleave(tmp_path):
    """The augment stage holds a per-dataset lock: a second run waits for the first."""
    from bihil.atomic import folder_lock

    folder = tmp_path / "processed" / "balls"
    script = (
        "import sys, time\nfrom bihil.atomic import folder_lock\n"
        f"with folder_lock({str(folder)!r}, 'augment'):\n"
        "    print('start', time.monotonic(), flush=True); time.sleep(1.5)\n"
        "    print('end', time.monotonic(), flush=True)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    procs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env)
             for _ in range(2)]  # fmt: skip
    spans = []
    for p in procs:
        out, _ = p.communicate(timeout=120)
        times = dict(line.split()[:2] for line in out.splitlines() if line.split()[0] in ("start", "end"))
        spans.append((float(times["start"]), float(times["end"])))
    (a0, a1), (b0, b1) = sorted(spans)
    with folder_lock(folder, "augment"):  # free again once both are done (the kernel released it)
        pass
    tally("two augment runs at once", b0 >= a1, False)


def test_tally():
    """The count the issue asks for: cases tried, caught with a clear message, data lost (goal 0)."""
    tried = [c for c in CASES if c in TALLY]
    caught = [c for c in tried if TALLY[c]["caught"]]
    lost = [c for c in tried if TALLY[c]["data_lost"]]
    print(
        f"\nfault injection: {len(tried)} cases tried, {len(caught)} caught with a clear message, {len(lost)} data lost"
    )
    assert tried == list(CASES), f"not tried: {sorted(set(CASES) - set(tried))}"
    assert caught == tried and not lost
