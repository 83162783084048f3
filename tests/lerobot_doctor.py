"""LeRobot's dataset doctor (`lerobot-doctor check --json`, a dev dependency) on an export: {check: severity}.

The structural checks (layout and metadata, timestamps, videos, episode bounds, feature shapes, paths) must pass on
every export; the others grade the data (action jumps, near-duplicate episodes, outliers, a 42-value action is
"unusually large") and may warn on a tiny test dataset."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

STRUCTURAL = (
    "Metadata & Format Compliance",
    "Temporal Consistency",
    "Video Integrity",
    "Episode Health",
    "Feature Consistency",
    "Portability",
)
TIMEOUT_S = 600


def doctor(export: Path) -> dict[str, str]:
    exe = Path(sys.executable).with_name("lerobot-doctor")
    run = subprocess.run(
        [str(exe), "check", "--json", str(export)], capture_output=True, text=True, timeout=TIMEOUT_S, check=False
    )
    try:
        report = json.loads(run.stdout)
    except json.JSONDecodeError as e:
        raise AssertionError(
            f"lerobot-doctor on {export}: no JSON report (exit {run.returncode}): {run.stderr[-2000:]}"
        ) from e
    return {c["name"]: c["severity"] for c in report["checks"]}


def assert_structurally_sound(export: Path) -> dict[str, str]:
    seen = doctor(export)
    missing = [c for c in STRUCTURAL if c not in seen]
    assert not missing, f"lerobot-doctor ran no {missing} check on {export}: {seen}"
    bad = {c: seen[c] for c in STRUCTURAL if seen[c] != "PASS"}
    assert not bad, f"lerobot-doctor on {export}: {bad} (all: {seen})"
    assert "FAIL" not in seen.values(), seen
    return seen
