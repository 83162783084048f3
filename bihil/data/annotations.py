"""Import of subtask-boundary annotations: CSV and Label Studio JSON, validated, to `annotations.parquet`.

Formats (samples: `docs/annotations/`):

- CSV with a header that says the unit:
  `episode,start_s,end_s,instruction` (seconds from the episode start; a segment ends where the next
  starts) or `episode,start_frame,end_frame,instruction` (0-based camera frame indices, both ends
  inclusive: start_s = start_frame / rate, end_s = (end_frame + 1) / rate). Extra columns are ignored.
  This is what the scripted operator writes beside each recording (`<episode_id>.annotations.csv`).
- Label Studio's JSON export (Export -> JSON) of a video project labelled with `<TimelineLabels>` on a
  `<Video frameRate="100">` (labelling config: `docs/annotations/label_studio_config.xml`). Each task is
  one episode: `data.episode` if the task has it, else the video file's name (Label Studio's upload
  prefix `xxxxxxxx-` is stripped). A region's `value.ranges` are 1-based frame numbers, both ends
  inclusive, so frame f is our frame_index f - 1: start_s = (start - 1) / fps, end_s = end / fps.
  Regions of the older audio-sync template (`value.start`/`value.end` in seconds with `value.labels`)
  are read too. Tasks need exactly one non-cancelled annotation.

An instruction matches the task's vocabulary (`task.subtasks`) by its instruction or its name, ignoring
case, repeated spaces and a final period. Every problem is collected with its file and line; if there is
any, nothing is imported and one AnnotationError lists them all."""

from __future__ import annotations

import bisect
import csv
import difflib
import io
import json
import json.decoder
import json.scanner
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from bihil.annotation_csv import write_csv  # noqa: F401 (the format, below recording and this module)
from bihil.atomic import atomic_path
from bihil.data.episodes import read_episodes
from bihil.data.layout import ANNOTATION_COLUMNS, DatasetLayout

SECONDS, FRAMES, LS_FRAMES = "s", "frame", "label_studio_frame"
_CSV_UNITS = {SECONDS: ("start_s", "end_s"), FRAMES: ("start_frame", "end_frame")}
_LS_UPLOAD_PREFIX = re.compile(r"^[0-9a-f]{8}-")
_VIDEO_SUFFIXES = (".mp4", ".webm", ".mov", ".mkv", ".avi")


@dataclass(frozen=True)
class Problem:
    file: str
    line: int | None
    message: str
    # The episode a reading problem spoils (its other segments are not checked then: a segment that could
    # not be read would also show up as a gap or a missing subtask, the same mistake reported twice).
    episode: str | None = None

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.message}" if self.line else f"{self.file}: {self.message}"


class AnnotationError(ValueError):
    """Annotations that do not import; `problems` lists every one (file, line, message)."""

    def __init__(self, problems: list[Problem]):
        self.problems = list(problems)
        files = sorted({p.file for p in self.problems})
        head = f"{len(self.problems)} annotation problem(s) in {', '.join(files)}; nothing was imported:"
        super().__init__("\n  ".join([head, *map(str, self.problems)]))


@dataclass
class RawSegment:
    """One segment as read, before its episode, unit and instruction are checked."""

    file: str
    line: int
    episode_id: str
    start: float
    end: float
    unit: str
    instruction: str


# --- readers -----------------------------------------------------------------------------------------


def read_csv(path: str | Path) -> tuple[list[RawSegment], list[Problem]]:
    path = Path(path)
    segs: list[RawSegment] = []
    problems: list[Problem] = []

    def bad(line: int | None, msg: str) -> None:
        problems.append(Problem(str(path), line, msg))

    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's BOM is not part of the header
    except (OSError, UnicodeDecodeError) as e:
        bad(None, f"cannot read: {e}")
        return segs, problems
    reader = csv.DictReader(io.StringIO(text))
    header = [h.strip() for h in (reader.fieldnames or [])]
    reader.fieldnames = header
    units = [u for u, cols in _CSV_UNITS.items() if set(cols) <= set(header)]
    missing = [c for c in ("episode", "instruction") if c not in header]
    if missing or len(units) != 1:
        want = " or ".join(f"episode,{a},{b},instruction" for a, b in _CSV_UNITS.values())
        why = "both time units" if len(units) > 1 else "no unit" if not units else f"no {missing}"
        bad(1, f"header must be {want} (the unit is explicit); found {','.join(header) or 'nothing'} ({why})")
        return segs, problems
    unit = units[0]
    start_col, end_col = _CSV_UNITS[unit]
    for row in reader:
        line = reader.line_num
        if None in row:
            bad(line, f"more fields than the header's {len(header)}")
            continue
        values = {k: (v or "").strip() for k, v in row.items()}
        if not any(values.values()):
            continue
        empty = [c for c in ("episode", start_col, end_col, "instruction") if not values.get(c)]
        if empty:
            bad(line, f"empty field(s) {empty}")
            continue
        times = []
        for col in (start_col, end_col):
            value = _number(values[col], integer=unit == FRAMES)
            if value is None:
                kind = "an integer frame index" if unit == FRAMES else "a finite number of seconds"
                bad(line, f"{col} {values[col]!r} is not {kind}")
            times.append(value)
        if None in times:
            continue
        segs.append(RawSegment(str(path), line, values["episode"], times[0], times[1], unit, values["instruction"]))
    if not segs and not problems:
        bad(None, "no segments")
    return segs, problems


def _number(text: str, integer: bool) -> float | None:
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        return None
    return float(value) if math.isfinite(value) else None


def _load_json_with_lines(text: str) -> tuple[Any, dict[int, int]]:
    """Parse JSON and remember the line each object starts on (by id(obj): the result keeps them alive)."""
    newlines = [m.start() for m in re.finditer("\n", text)]
    lines: dict[int, int] = {}
    decoder = json.JSONDecoder()

    def parse_object(s_and_end, *args):  # type: ignore[no-untyped-def]
        obj, end = json.decoder.JSONObject(s_and_end, *args)
        lines[id(obj)] = bisect.bisect_left(newlines, s_and_end[1] - 1) + 1
        return obj, end

    decoder.parse_object = parse_object  # type: ignore[attr-defined]
    # The pure-Python scanner calls context.parse_object; the C one would not.
    decoder.scan_once = json.scanner.py_make_scanner(decoder)  # type: ignore[attr-defined]
    return decoder.decode(text), lines


def _ls_episode(task: dict[str, Any], known: set[str]) -> str | None:
    data = task.get("data") or {}
    if isinstance(data.get("episode"), str):
        return data["episode"]
    videos = [v for v in data.values() if isinstance(v, str) and v.lower().endswith(_VIDEO_SUFFIXES)]
    if not videos:
        return None
    stem = Path(videos[0].split("?")[0]).stem
    if stem in known:
        return stem
    stripped = _LS_UPLOAD_PREFIX.sub("", stem)
    return stripped if stripped in known else next((e for e in known if stem.endswith("-" + e)), stripped)


_SEGMENT_TYPES = ("timelinelabels", "labels")  # the region types of the two templates we read


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _looks_like_segment(region: dict[str, Any], value: dict[str, Any]) -> bool:
    """A region meant as a segment (its type says so, or it has frame ranges or start/end times)."""
    return region.get("type") in _SEGMENT_TYPES or "ranges" in value or ("start" in value and "end" in value)


def read_label_studio(path: str | Path, known_episodes: set[str]) -> tuple[list[RawSegment], list[Problem]]:
    path = Path(path)
    segs: list[RawSegment] = []
    problems: list[Problem] = []

    def bad(line: int | None, msg: str, episode: str | None = None) -> None:
        problems.append(Problem(str(path), line, msg, episode))

    try:
        tasks, lines = _load_json_with_lines(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        bad(None, f"cannot read: {e}")
        return segs, problems
    except json.JSONDecodeError as e:
        bad(e.lineno, f"not valid JSON: {e.msg} (column {e.colno})")
        return segs, problems
    if isinstance(tasks, dict):
        tasks = [tasks]
    if not isinstance(tasks, list):
        bad(1, "a Label Studio JSON export is a list of tasks")
        return segs, problems
    for task in tasks:
        if not isinstance(task, dict):
            bad(None, "a task is not an object")
            continue
        tline = lines.get(id(task))
        episode = _ls_episode(task, known_episodes)
        if episode is None:
            bad(tline, "task names no episode: give it data.episode or a video file named <episode_id>.mp4")
            continue
        anns = [a for a in task.get("annotations") or [] if isinstance(a, dict) and not a.get("was_cancelled")]
        if len(anns) != 1:
            bad(
                tline,
                f"task of episode {episode} has {len(anns)} non-cancelled annotations; import needs one",
            )
            continue
        for region in anns[0].get("result") or []:
            value = region.get("value") if isinstance(region, dict) else None
            rline = lines.get(id(region), tline)
            if not isinstance(value, dict):
                continue
            labels = value.get("timelinelabels", value.get("labels"))
            if labels is None:
                if _looks_like_segment(region, value):  # a segment whose labels are under a key we do not read
                    keys = ", ".join(sorted(map(str, value)))
                    bad(
                        rline,
                        f"region has times but no 'timelinelabels' (or 'labels') key for its instruction; "
                        f"its value has keys {keys}",
                        episode,
                    )
                continue  # a region of another control (a comment, a box): not a segment
            if not isinstance(labels, list) or len(labels) != 1 or not isinstance(labels[0], str):
                bad(rline, episode=episode, msg=f"a segment carries one instruction; found {labels!r}")
                continue
            if "ranges" in value:
                for rng in value["ranges"] or []:
                    start, end = (rng.get(k) if isinstance(rng, dict) else None for k in ("start", "end"))
                    line = lines.get(id(rng), rline)
                    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (start, end)):
                        bad(line, episode=episode, msg=f"range needs integer start and end frames; found {rng!r}")
                    elif start < 1:
                        bad(
                            line,
                            episode=episode,
                            msg=f"out-of-range start frame {start}: Label Studio frames start at 1",
                        )
                    else:
                        segs.append(RawSegment(str(path), line, episode, start, end, LS_FRAMES, labels[0]))
            elif _is_number(value.get("start")) and _is_number(value.get("end")):
                start, end = float(value["start"]), float(value["end"])
                if not (math.isfinite(start) and math.isfinite(end)):
                    bad(
                        rline,
                        episode=episode,
                        msg=f"start {value['start']!r} and end {value['end']!r} must be finite numbers of seconds",
                    )
                    continue
                segs.append(RawSegment(str(path), rline, episode, start, end, SECONDS, labels[0]))
            elif "start" in value or "end" in value:
                bad(
                    rline,
                    f"start {value.get('start')!r} and end {value.get('end')!r} must be finite numbers of seconds",
                    episode,
                )
            else:
                bad(rline, episode=episode, msg="region has labels but neither ranges (frames) nor start/end (seconds)")
    if not segs and not problems:
        bad(None, "no segments")
    return segs, problems


def read_annotation_file(path: str | Path, known_episodes: set[str]) -> tuple[list[RawSegment], list[Problem]]:
    path = Path(path)
    if not path.is_file():
        return [], [Problem(str(path), None, "annotation file not found")]
    if path.suffix.lower() == ".csv":
        return read_csv(path)
    if path.suffix.lower() == ".json":
        return read_label_studio(path, known_episodes)
    return [], [Problem(str(path), None, "unknown annotation format: expected .csv or .json (Label Studio)")]


# --- validation --------------------------------------------------------------------------------------


def normalize(text: str) -> str:
    return " ".join(text.lower().replace("_", " ").split()).rstrip(".")


class Vocabulary:
    """The task's subtasks: lookup by instruction or name, with a closest-match suggestion."""

    def __init__(self, subtasks: list[dict[str, str]], suggest_cutoff: float):
        if not subtasks:
            raise ValueError("the task has no subtasks (task.subtasks)")
        self.instructions = [s["instruction"] for s in subtasks]
        self.names = [s["name"] for s in subtasks]
        self._index: dict[str, int] = {}
        for i, s in enumerate(subtasks):
            self._index.setdefault(normalize(s["instruction"]), i)
            self._index.setdefault(normalize(s["name"]), i)
        self.cutoff = suggest_cutoff

    def lookup(self, text: str) -> int | None:
        return self._index.get(normalize(text))

    def suggest(self, text: str) -> str | None:
        keys = list(self._index)
        match = difflib.get_close_matches(normalize(text), keys, n=1, cutoff=self.cutoff)
        return self.instructions[self._index[match[0]]] if match else None


def _seconds(seg: RawSegment, rate_hz: float) -> tuple[float, float]:
    if seg.unit == SECONDS:
        return seg.start, seg.end
    if seg.unit == FRAMES:
        return seg.start / rate_hz, (seg.end + 1) / rate_hz
    return (seg.start - 1) / rate_hz, seg.end / rate_hz  # LS_FRAMES


def _where(seg: RawSegment) -> str:
    return f"line {seg.line}" if seg.line else seg.file


def validate_episode(
    episode_id: str,
    segs: list[RawSegment],
    episode: dict[str, Any],
    vocab: Vocabulary,
    cfg: dict[str, Any],
) -> tuple[list[dict[str, Any]], list[Problem]]:
    """Check one episode's segments (all from one file); the rows to import, or the problems."""
    problems: list[Problem] = []
    duration = float(episode["duration_s"])
    camera_rate = float(episode["camera_rate_hz"])
    tol, range_tol = float(cfg["boundary_tolerance_s"]), float(cfg["range_tolerance_s"])

    def bad(seg: RawSegment, msg: str) -> None:
        problems.append(Problem(seg.file, seg.line, f"episode {episode_id}: {msg}"))

    # Checks that follow from an earlier problem (the gap a reversed segment leaves, the subtask a
    # misspelling hides) are skipped, so each mistake is reported once.
    rows: list[tuple[RawSegment, float, float, int | None]] = []
    untimed = unknown = False
    for seg in segs:
        index = vocab.lookup(seg.instruction)
        if index is None:
            unknown = True
            hint = vocab.suggest(seg.instruction)
            bad(
                seg,
                f"unknown instruction {seg.instruction!r}" + (f"; did you mean {hint!r}?" if hint else ""),
            )
        rate = (float(cfg["label_studio_fps"]) or camera_rate) if seg.unit == LS_FRAMES else camera_rate
        start, end = _seconds(seg, rate)
        timed = True
        if end <= start:
            bad(seg, f"reversed or empty segment: ends at {end:.3f} s, not after its start {start:.3f} s")
            timed = False
        if start < -range_tol:
            bad(seg, f"out-of-range start {start:.3f} s: before the episode start")
            timed = False
        if end > duration + range_tol:
            bad(seg, f"out-of-range end {end:.3f} s: past the episode's end at {duration:.3f} s")
            timed = False
        if timed:
            rows.append((seg, max(start, 0.0), min(end, duration), index))
        untimed |= not timed
    rows.sort(key=lambda r: r[1])
    if not untimed:
        for (a, _, a_end, _), (b, b_start, _, _) in zip(rows, rows[1:], strict=False):
            if b_start - a_end > tol:
                bad(b, f"gap of {b_start - a_end:.3f} s after the segment on {_where(a)} (tolerance {tol} s)")
            elif a_end - b_start > tol:
                bad(b, f"overlaps the segment on {_where(a)} by {a_end - b_start:.3f} s (tolerance {tol} s)")
        if rows:
            edge = float(cfg["max_edge_gap_s"])
            if rows[0][1] > edge:
                bad(rows[0][0], f"first segment starts at {rows[0][1]:.3f} s: more than {edge} s unannotated")
            if duration - rows[-1][2] > edge:
                bad(rows[-1][0], f"last segment ends {duration - rows[-1][2]:.3f} s before the episode's end")
    # The subtask sequence: the vocabulary in order (or a prefix of it).
    seen: dict[int, RawSegment] = {}
    for seg, _, _, index in rows:
        if index is None:
            continue
        if index in seen:
            bad(seg, f"subtask {vocab.instructions[index]!r} annotated twice (also {_where(seen[index])})")
        elif seen and index < max(seen):
            bad(
                seg,
                f"subtask {vocab.instructions[index]!r} (#{index + 1}) comes after "
                f"{vocab.instructions[max(seen)]!r} (#{max(seen) + 1}): out of the task's order",
            )
        seen.setdefault(index, seg)
    if seen and not unknown and not untimed:
        # A demo the recording marks unsuccessful ends early: its annotation covers a prefix of the task.
        complete = cfg["require_all_subtasks"] and episode.get("success", True) is not False
        upto = len(vocab.instructions) if complete else max(seen) + 1
        for index in range(upto):
            if index not in seen:
                msg = f"episode {episode_id}: missing subtask {vocab.instructions[index]!r} (#{index + 1})"
                problems.append(Problem(segs[0].file, None, msg))
    if problems:
        return [], problems
    out = []
    for i, (seg, start, end, index) in enumerate(rows):
        assert index is not None
        out.append(
            {
                "episode_id": episode_id,
                "segment": i,
                "subtask_index": index,
                "instruction": vocab.instructions[index],
                "start_s": start,
                "end_s": end,
                "source_file": seg.file,
                "source_line": seg.line,
            }
        )
    return out, []


def import_annotations(
    files: list[str | Path],
    subtasks: list[dict[str, str]],
    episodes: dict[str, dict[str, Any]],
    annotate_cfg: dict[str, Any],
    episodes_file: str = "episodes.parquet",
    unconverted: dict[str, str] | None = None,
) -> pa.Table:
    """Read and validate every file; the annotation table, or one AnnotationError listing every problem.
    `unconverted`: episode id -> why it is not in the episode table although its recording exists (it
    failed to convert, or was not converted yet), said instead of a closest-name suggestion."""
    unconverted = unconverted or {}
    vocab = Vocabulary(subtasks, float(annotate_cfg["suggest_cutoff"]))
    known = set(episodes)
    problems: list[Problem] = []
    by_episode: dict[str, list[RawSegment]] = {}
    spoiled: set[str] = set()
    for f in files:
        segs, probs = read_annotation_file(f, known)
        problems += probs
        spoiled |= {p.episode for p in probs if p.episode is not None}
        for seg in segs:
            by_episode.setdefault(seg.episode_id, []).append(seg)
    rows: list[dict[str, Any]] = []
    for ep, segs in by_episode.items():
        files_of = sorted({s.file for s in segs})
        if ep not in known and ep in unconverted:
            for f in files_of:
                line = min(s.line for s in segs if s.file == f)
                problems.append(Problem(f, line, f"episode {ep} is not in {episodes_file}: {unconverted[ep]}"))
            continue
        if ep not in known:
            hint = difflib.get_close_matches(ep, sorted(known), n=1, cutoff=float(annotate_cfg["suggest_cutoff"]))
            for f in files_of:
                line = min(s.line for s in segs if s.file == f)
                msg = f"unknown episode {ep!r} (not in {episodes_file})"
                problems.append(Problem(f, line, msg + (f"; did you mean {hint[0]!r}?" if hint else "")))
            continue
        if len(files_of) > 1:
            for f in files_of[1:]:
                line = min(s.line for s in segs if s.file == f)
                problems.append(Problem(f, line, f"episode {ep} is annotated in {files_of[0]} too"))
            continue
        if ep in spoiled:
            continue  # its reading problem is reported; the gaps it leaves would be the same mistake again
        ep_rows, probs = validate_episode(ep, segs, episodes[ep], vocab, annotate_cfg)
        rows += ep_rows
        problems += probs
    if annotate_cfg["require_every_episode"]:
        for ep in episodes:
            if ep not in by_episode:
                problems.append(
                    Problem(
                        episodes_file,
                        None,
                        f"episode {ep} has no annotations (read: {', '.join(map(str, files)) or 'no files'})",
                    )
                )
    if problems:
        raise AnnotationError(problems)
    rows.sort(key=lambda r: (r["episode_id"], r["segment"]))
    return annotation_table(rows)


def annotation_table(rows: list[dict[str, Any]]) -> pa.Table:
    schema = pa.schema(
        [
            ("episode_id", pa.string()),
            ("segment", pa.int16()),
            ("subtask_index", pa.int16()),
            ("instruction", pa.string()),
            ("start_s", pa.float64()),
            ("end_s", pa.float64()),
            ("source_file", pa.string()),
            ("source_line", pa.int32()),
        ]
    )
    assert tuple(schema.names[: len(ANNOTATION_COLUMNS)]) == ANNOTATION_COLUMNS
    return pa.Table.from_pylist(rows, schema=schema)


def source_files(layout: DatasetLayout, sources: list[str]) -> list[Path]:
    """The annotation files that `data.annotate.sources` names (globs relative to the raw task folder)."""
    out: list[Path] = []
    for pattern in sources:
        p = Path(pattern).expanduser()
        if any(ch in pattern for ch in "*?["):
            base, pat = (Path(p.anchor), str(p.relative_to(p.anchor))) if p.is_absolute() else (layout.raw_dir, pattern)
            out += sorted(f for f in base.glob(pat) if not f.name.startswith("."))
        else:
            out.append(p if p.is_absolute() else layout.raw_dir / p)
    return list(dict.fromkeys(out))


def unconverted(layout: DatasetLayout, episodes: dict[str, Any]) -> dict[str, str]:
    """Episodes whose recording is in the raw folder but not in the episode table, and why: the error of
    the last conversion run (`convert_failures.json`), or that none has converted it yet."""
    from bihil.data.convert import read_failures
    from bihil.data.layout import episode_id_from_mcap

    failed = {episode_id_from_mcap(Path(name)): error for name, error in read_failures(layout).items()}
    out = {}
    for mcap in layout.mcap_files():
        ep = episode_id_from_mcap(mcap)
        if ep in episodes:
            continue
        if ep in failed:
            out[ep] = f"its recording failed to convert ({failed[ep]}); fix or re-record it, then convert again"
        else:
            out[ep] = f"its recording {mcap} has not been converted yet; run the convert stage first"
    return out


def import_for_config(cfg: dict[str, Any]) -> Path:
    """The annotate stage: import the configured files into `annotations.parquet` (atomically)."""
    layout = DatasetLayout.from_config(cfg)
    episodes = read_episodes(layout.episodes_path)
    acfg = cfg["data"]["annotate"]
    files = source_files(layout, list(acfg["sources"]))
    if not files:
        raise AnnotationError(
            [
                Problem(
                    str(layout.raw_dir),
                    None,
                    f"no annotation files match {list(acfg['sources'])} (data.annotate.sources)",
                )
            ]
        )
    table = import_annotations(
        files, list(cfg["task"]["subtasks"]), episodes, acfg, str(layout.episodes_path), unconverted(layout, episodes)
    )
    with atomic_path(layout.annotations_path) as tmp:
        pq.write_table(table, tmp)
    return layout.annotations_path
