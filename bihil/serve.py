"""Run the full pipeline the way a deployment runs: a local Prefect server, the served deployment
`bihil/full-pipeline`, one deployment run with the given Hydra overrides, then everything stopped.

    .venv/bin/python -m bihil.serve [overrides...]     e.g. task=balls profile=quick (what scripts/pipeline.sh runs)
    .venv/bin/python -m bihil.serve --ui               only the server (UI at http://127.0.0.1:4200) until Ctrl-C
    .venv/bin/python -m bihil.serve --serve            the server and the served deployment until Ctrl-C: run it
                                                       from the Prefect CLI in another terminal (it prints how)

The server listens on `pipeline.server.host:port` (127.0.0.1:4200) with its SQLite database under the
repository (`pipeline.server.home`, `.prefect/`), so the runs stay browsable: start `--ui` later and look.
A server that already answers there (e.g. a `--ui` one in another terminal) is used and left running, unless it
serves another pipeline (`server_for_this_run`): then this run starts its own on the next free port.
Every process started here gets PREFECT_API_URL, so the flow's process-pool workers talk to this server
instead of each starting a temporary one."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from datetime import datetime
from pathlib import Path
from typing import Any

from bihil.paths import PROJECT_ROOT, resolve, run_root
from bihil.runs_layout import RunsLayout

FLOW_FILE = PROJECT_ROOT / "flows" / "pipeline.py"
DEPLOYMENT = "bihil/full-pipeline"
PORT_SEARCH = 20  # ports after pipeline.server.port tried for a run's own server when another pipeline uses it
RUNNER_FRESH_POLLS = 5  # a runner that polled within this many pipeline.server.poll_s is serving
SERVER_LOG = "server.log"


class ServeError(RuntimeError):
    pass


def prefect_env(server: dict[str, Any]) -> dict[str, str]:
    """The environment of every Prefect process here: the repo-local home and database, this server."""
    home = resolve(server["home"])
    url = f"http://{server['host']}:{server['port']}/api"
    return {
        "PREFECT_HOME": str(home),
        "PREFECT_API_DATABASE_CONNECTION_URL": f"sqlite+aiosqlite:///{home / server['database']}",
        "PREFECT_API_URL": url,
        "PREFECT_UI_API_URL": url,
        "PREFECT_SERVER_API_HOST": str(server["host"]),
        "PREFECT_SERVER_API_PORT": str(server["port"]),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",  # no network at run time
        "PREFECT_RUNNER_POLL_FREQUENCY": str(max(1, int(server["poll_s"]))),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }


def _get_json(url: str | urllib.request.Request, timeout: float = 5.0) -> Any:
    with urllib.request.urlopen(url, timeout=timeout) as resp:  # noqa: S310 (a local http URL we built)
        return json.loads(resp.read() or b"null")


def _post_json(url: str, body: Any, timeout: float = 5.0) -> Any:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})  # fmt: skip
    return _get_json(req, timeout)


def healthy(api_url: str) -> bool:
    try:
        return _get_json(f"{api_url}/health", timeout=2.0) is True
    except (OSError, ValueError):
        return False


def port_free(host: str, port: int) -> bool:
    """Whether a server could listen there now (SO_REUSEADDR as servers set it: connections of an earlier
    server still in TIME_WAIT do not count)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _prefect_bin() -> str:
    exe = Path(sys.executable).with_name("prefect")
    return str(exe) if exe.exists() else "prefect"


def _tail(path: Path, n: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stop(proc: subprocess.Popen | None, timeout_s: float, first: int = signal.SIGTERM) -> None:
    """Signal the process's group (it was started in a session of its own) until the leader and every
    process left in its group are gone, escalating to SIGTERM and SIGKILL after `timeout_s` each."""
    if proc is None:
        return
    for sig in (first, signal.SIGTERM, signal.SIGKILL):
        if proc.poll() is not None and not group_alive(proc.pid):
            return
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            proc.poll()
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None and not group_alive(proc.pid):
                return
            time.sleep(0.1)


def pipeline_in_use(api_url: str, poll_s: float) -> str | None:
    """Why the server at `api_url` serves another pipeline now (a run of the deployment running or pending, or
    a runner that polled for it within the last few polls), or None."""
    flow, name = DEPLOYMENT.split("/")
    runs = {
        "flow_runs": {"state": {"type": {"any_": ["RUNNING", "PENDING"]}}},
        "deployments": {"name": {"any_": [name]}},
    }
    try:  # urllib's HTTPError is an OSError: a server that does not answer these serves no pipeline of ours
        active = int(_post_json(f"{api_url}/flow_runs/count", runs) or 0)
    except (OSError, ValueError, TypeError):
        return None
    if active:
        return f"{active} run(s) of {DEPLOYMENT} running or pending"
    try:
        dep = _get_json(f"{api_url}/deployments/name/{flow}/{name}")
    except (OSError, ValueError):  # 404: never deployed here
        return None
    polled = (dep or {}).get("last_polled")
    if polled:
        age = (datetime.now().astimezone() - datetime.fromisoformat(polled.replace("Z", "+00:00"))).total_seconds()
        if age < RUNNER_FRESH_POLLS * poll_s:
            return f"a runner polled for {DEPLOYMENT} {age:.0f} s ago"
    return None


def server_for_this_run(server: dict[str, Any]) -> dict[str, Any]:
    """The configured server, or, when another pipeline is served on it (another checkout or terminal), one of
    this run's own on the next free port with its own database. Two pipelines on one server serve one
    deployment, so a run could go to the other's runner (its code, its directory), and the first to finish would
    stop the server under the other (2026-12-24: a balls run killed when a cups pipeline ended)."""
    host, port, poll = str(server["host"]), int(server["port"]), float(server["poll_s"])
    url = prefect_env(server)["PREFECT_API_URL"]
    why = pipeline_in_use(url, poll) if healthy(url) else None
    if why is None:
        return server
    for other in range(port + 1, port + 1 + PORT_SEARCH):
        if port_free(host, other):
            print(f"serve: the Prefect server at {url} serves another pipeline ({why}); this run starts its own "
                  f"on {host}:{other}", flush=True)  # fmt: skip
            return dict(server, port=other, database=f"{Path(server['database']).stem}-{other}.db")
    raise ServeError(f"the Prefect server at {url} serves another pipeline ({why}) and ports {port + 1}-"
                     f"{port + PORT_SEARCH} are taken: set pipeline.server.port=<free port>")  # fmt: skip


def start_server(server: dict[str, Any], env: dict[str, str]) -> subprocess.Popen | None:
    """Start `prefect server start` and wait until it answers; None when one already answers there."""
    url = env["PREFECT_API_URL"]
    if healthy(url):
        print(f"serve: using the Prefect server already running at {url}", flush=True)
        return None
    host, port = str(server["host"]), int(server["port"])
    if not port_free(host, port):
        raise ServeError(f"{host}:{port} is in use by something that is not a Prefect server; "
                         "set pipeline.server.port=<free port>")  # fmt: skip
    home = Path(env["PREFECT_HOME"])
    home.mkdir(parents=True, exist_ok=True)
    log_path = home / SERVER_LOG
    cmd = [_prefect_bin(), "server", "start", "--host", host, "--port", str(port), "--analytics-off"]
    with log_path.open("ab") as log:
        proc = subprocess.Popen(cmd, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT,
                                cwd=run_root(), start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + float(server["startup_timeout_s"])
    while not healthy(url):
        if proc.poll() is not None:
            raise ServeError(f"prefect server exited with {proc.returncode}; {log_path}:\n{_tail(log_path)}")
        if time.monotonic() > deadline:
            stop(proc, float(server["stop_timeout_s"]))
            raise ServeError(f"prefect server did not answer at {url} within "
                             f"pipeline.server.startup_timeout_s={server['startup_timeout_s']}; {log_path}:\n"
                             f"{_tail(log_path)}")  # fmt: skip
        time.sleep(float(server["poll_s"]))
    print(f"serve: Prefect server at {url} (UI http://{host}:{port}, log {log_path})", flush=True)
    return proc


def _deployment_updated(api_url: str) -> datetime | None:
    """When the deployment was last written (a starting `serve` rewrites it); None when there is none."""
    try:
        dep = _get_json(f"{api_url}/deployments/name/{DEPLOYMENT}")
    except (urllib.error.HTTPError, OSError, ValueError):
        return None
    stamp = (dep or {}).get("updated")
    return datetime.fromisoformat(stamp.replace("Z", "+00:00")) if stamp else None


def start_serving(server: dict[str, Any], env: dict[str, str]) -> subprocess.Popen:
    """`python flows/pipeline.py --serve`, and wait until it has (re)registered the deployment."""
    since = datetime.now().astimezone()
    proc = subprocess.Popen([sys.executable, str(FLOW_FILE), "--serve"], env={**os.environ, **env},
                            cwd=run_root(), start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + float(server["deployment_timeout_s"])
    while True:
        updated = _deployment_updated(env["PREFECT_API_URL"])
        if updated is not None and updated >= since:
            return proc
        if proc.poll() is not None:
            raise ServeError(f"{FLOW_FILE} --serve exited with {proc.returncode} before serving {DEPLOYMENT}")
        if time.monotonic() > deadline:
            stop(proc, float(server["stop_timeout_s"]), signal.SIGINT)
            raise ServeError(f"{DEPLOYMENT} was not served within pipeline.server.deployment_timeout_s="
                             f"{server['deployment_timeout_s']}")  # fmt: skip
        time.sleep(float(server["poll_s"]))


def run_deployment(overrides: list[str], server: dict[str, Any], env: dict[str, str], serving) -> int:
    """`prefect deployment run bihil/full-pipeline --watch` with the overrides; its exit status."""
    params = json.dumps({"overrides": list(overrides)})
    cmd = [_prefect_bin(), "deployment", "run", DEPLOYMENT, "--params", params, "--watch"]
    proc = subprocess.Popen(cmd, env={**os.environ, **env}, cwd=run_root(), start_new_session=True)
    try:
        while proc.poll() is None:
            if serving.poll() is not None:
                raise ServeError(f"the serving process exited with {serving.returncode} during the run")
            time.sleep(float(server["poll_s"]))
    finally:
        stop(proc, float(server["stop_timeout_s"]))
    return int(proc.returncode)


def serving_help(api_url: str) -> str:
    """What `--serve` prints: how to run the served deployment from the Prefect CLI in another terminal."""
    return (
        f"serve: {DEPLOYMENT} is served (Ctrl-C stops it and the server). Run it from another terminal:\n"
        f"  export PREFECT_API_URL={api_url}\n"
        f'  .venv/bin/prefect deployment run {DEPLOYMENT} --params \'{{"overrides": ["profile=test"]}}\' --watch'
    )


def print_summary(cfg: dict[str, Any]) -> None:
    path = RunsLayout.from_config(cfg).summary_path
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        print(f"serve: no pipeline summary at {path}", flush=True)
        return
    sys.path.insert(0, str(FLOW_FILE.parent))
    from pipeline import print_summary as show  # flows/pipeline.py (flows/ is not a package)

    show(doc)


class _Interrupted(KeyboardInterrupt):
    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupt(signum: int, frame) -> None:  # noqa: ANN001 (a signal handler's frame)
    raise _Interrupted(signum)


class _no_interrupts:
    """While the processes started here are being stopped: Ctrl-C / SIGTERM are noted, not raised (each
    `stop` escalates to SIGKILL after pipeline.server.stop_timeout_s on its own)."""

    def __enter__(self) -> None:
        self.old = {sig: signal.signal(sig, self._note) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _note(self, signum: int, frame) -> None:  # noqa: ANN001
        print("serve: still stopping the processes (each is killed after pipeline.server.stop_timeout_s)",
              flush=True)  # fmt: skip

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self.old.items():
            signal.signal(sig, handler)


def stages_progress(cfg: dict[str, Any], since: float) -> str:
    """Which stages finished in this run (their stage record written since `since`), which were done
    before, and which did not finish; a rerun skips the finished ones and resumes training."""
    from bihil import pipeline as pl

    done, before, todo = [], [], []
    for stage in pl.plan(cfg):
        if pl.switched_off(cfg, stage):
            continue
        path = pl.record_path(cfg, stage)
        mtime = path.stat().st_mtime if path.is_file() else None
        (todo if mtime is None else done if mtime >= since else before).append(stage.id)
    parts = [f"finished in this run: {', '.join(done) or 'none'}"]
    if before:
        parts.append(f"done before: {', '.join(before)}")
    parts.append(f"not finished: {', '.join(todo) or 'none'}")
    return "; ".join(parts) + ". Run the same command again to resume."


def main(argv: list[str] | None = None) -> int:
    from bihil.config import compose_config, to_dict

    args = list(sys.argv[1:] if argv is None else argv)
    ui_only, serve_only = "--ui" in args, "--serve" in args
    overrides = [a for a in args if a not in ("--ui", "--serve")]
    cfg = to_dict(compose_config(overrides))  # here only for the server settings; the flow composes its own
    server = cfg["pipeline"]["server"]
    if not ui_only:  # a UI shares any server; a run or a runner gets one no other pipeline serves on
        server = server_for_this_run(server)
    env = prefect_env(server)
    srv = serving = None
    interrupted, started = 0, time.time()
    for sig in (signal.SIGINT, signal.SIGTERM):  # both stop everything (SIGINT even where it was ignored)
        signal.signal(sig, _raise_interrupt)
    try:
        srv = start_server(server, env)
        if ui_only:
            print(f"serve: Prefect UI at http://{server['host']}:{server['port']}; Ctrl-C stops it", flush=True)
            while srv is None or srv.poll() is None:
                time.sleep(float(server["poll_s"]))
            return int(srv.returncode or 0)
        serving = start_serving(server, env)
        if serve_only:
            print(serving_help(env["PREFECT_API_URL"]), flush=True)
            return int(serving.wait())
        t0 = time.monotonic()
        code = run_deployment(overrides, server, env, serving)
        print(f"serve: deployment run finished with status {code} after {time.monotonic() - t0:.0f} s", flush=True)
        print_summary(cfg)
        return code
    except KeyboardInterrupt as err:
        signum = getattr(err, "signum", signal.SIGINT)
        print(f"serve: {signal.Signals(signum).name}: stopping the run, the runner and the server", flush=True)
        interrupted = 128 + int(signum)
        return interrupted
    finally:
        with _no_interrupts():  # a second Ctrl-C must not leave the processes below running
            # SIGTERM: Prefect's runner cancels its flow runs and exits on it at once; it let a SIGINT wait out
            # the whole stop_timeout_s (30 s) on 2026-12-16 (a served test-profile pipeline stopped mid-training).
            stop(serving, float(server["stop_timeout_s"]))
            stop(srv, float(server["stop_timeout_s"]))
        if interrupted and not ui_only:
            print(f"serve: stopped. {stages_progress(cfg, started)}", flush=True)


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ServeError as err:
        print(f"serve: {err}", file=sys.stderr)
        sys.exit(1)
