"""The annotation CSV a person writes for one episode (one row per subtask segment): the recorder writes the
scripted operator's, `bihil.data.annotations` reads them. The format sits below both, so recording does not
import the dataset code it feeds."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from bihil.atomic import atomic_path

ANNOTATION_SUFFIX = ".annotations.csv"  # <episode_id>.annotations.csv beside each recording
HEADER = ("episode", "start_s", "end_s", "instruction")


def write_csv(path: str | Path, episode_id: str, segments: list[tuple[float, float, str]]) -> None:
    """Write one episode's segments (start_s, end_s, instruction) as the CSV a person would (atomically)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(HEADER)
    for start, end, instruction in segments:
        w.writerow([episode_id, f"{start:.3f}", f"{end:.3f}", instruction])
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")
