"""Reading the processed episode table (`episodes.parquet`) into plain dicts, for the stages after conversion.

List-valued metadata (`cameras`, `arms`, `joint_names`, ...) may be stored as list columns or, as in the MCAP
metadata record, as JSON strings: both read the same here."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from bihil.data.layout import EPISODE_ID

# Columns the stages after conversion need.
REQUIRED = (EPISODE_ID, "configuration", "duration_s", "joint_rate_hz", "camera_rate_hz", "cameras", "arms")
_LIST_FIELDS = ("cameras", "arms", "joint_names", "subtasks_completed", "excluded_s")


class EpisodeTableError(ValueError):
    """The episode table is missing or lacks what a stage needs (the message names the file)."""


def _decode(key: str, value: Any) -> Any:
    if key in _LIST_FIELDS and isinstance(value, str):
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value


def read_episodes(path: str | Path) -> dict[str, dict[str, Any]]:
    """`episode_id -> row` (plain Python values), in the table's order."""
    path = Path(path)
    if not path.is_file():
        raise EpisodeTableError(f"{path}: episode table not found; run the convert stage first")
    table = pq.read_table(path)
    missing = [c for c in REQUIRED if c not in table.column_names]
    if missing:
        raise EpisodeTableError(f"{path}: missing column(s) {missing}")
    rows: dict[str, dict[str, Any]] = {}
    for row in table.to_pylist():
        rows[str(row[EPISODE_ID])] = {k: _decode(k, v) for k, v in row.items()}
    return rows
