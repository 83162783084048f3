"""Annotation import: CSV (seconds, frames) and Label Studio JSON, every bad input reported by file and line,
nothing imported while there is a problem; the annotate flow through Prefect's harness."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from synthetic_dataset import write_synthetic_dataset

from bihil.data.annotations import AnnotationError, import_annotations, import_for_config
from bihil.data.episodes import read_episodes
from bihil.data.layout import ANNOTATION_COLUMNS, DatasetLayout
from bihil.paths import PROJECT_ROOT

SAMPLES = PROJECT_ROOT / "docs" / "annotations"


def load_flow(name: str):
    spec = importlib.util.spec_from_file_location(f"flows_{name}", PROJECT_ROOT / "flows" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def dataset(make_cfg):
    cfg = make_cfg()
    layout = DatasetLayout.from_config(cfg)
    syn = write_synthetic_dataset(layout.processed_dir, layout.raw_dir, cfg["task"]["subtasks"], n_episodes=4)
    return cfg, layout, syn


def rows_of(syn, cfg, ep):
    b = syn.boundaries[ep]
    return [[ep, f"{b[i]:.3f}", f"{b[i + 1]:.3f}", s["instruction"]] for i, s in enumerate(cfg["task"]["subtasks"])]


def write_rows(path: Path, rows, header="episode,start_s,end_s,instruction") -> Path:
    path.write_text("\n".join([header] + [",".join(map(str, r)) for r in rows]) + "\n")
    return path


def run_import(cfg, layout, files):
    acfg = {**cfg["data"]["annotate"], "require_every_episode": False}
    return import_annotations(files, cfg["task"]["subtasks"], read_episodes(layout.episodes_path), acfg)


def problems_of(cfg, layout, files) -> list[str]:
    with pytest.raises(AnnotationError) as err:
        run_import(cfg, layout, files)
    return [str(p) for p in err.value.problems]


def test_scripted_operator_csvs_import_to_annotations_parquet(dataset):
    cfg, layout, syn = dataset
    out = import_for_config(cfg)
    table = pq.read_table(out)
    assert tuple(table.column_names[: len(ANNOTATION_COLUMNS)]) == ANNOTATION_COLUMNS
    k = len(cfg["task"]["subtasks"])
    assert table.num_rows == k * len(syn.episodes)
    ep0 = table.filter(pc.field("episode_id") == syn.episodes[0]).to_pylist()
    assert [r["subtask_index"] for r in ep0] == list(range(k))
    assert [r["segment"] for r in ep0] == list(range(k))
    np.testing.assert_allclose([r["start_s"] for r in ep0], syn.boundaries[syn.episodes[0]][:-1])
    assert ep0[3]["instruction"] == cfg["task"]["subtasks"][3]["instruction"]
    assert ep0[3]["source_line"] == 5  # header is line 1


def test_shipped_samples_of_every_format_import_the_same_boundaries(dataset):
    cfg, layout, _ = dataset
    files = [SAMPLES / "balls_000.annotations.csv", SAMPLES / "balls_001.frames.csv",
             SAMPLES / "label_studio_export.json"]  # fmt: skip
    table = run_import(cfg, layout, files)
    k = len(cfg["task"]["subtasks"])
    assert sorted(set(table["episode_id"].to_pylist())) == [
        "balls_000",
        "balls_001",
        "balls_002",
        "balls_003",
    ]
    expected = np.arange(k + 1) * 0.25  # 25 frames of 10 ms each
    for ep in ["balls_000", "balls_001", "balls_002", "balls_003"]:
        rows = table.filter(pc.field("episode_id") == ep).to_pylist()
        np.testing.assert_allclose([r["start_s"] for r in rows], expected[:-1], atol=1e-9, err_msg=ep)
        np.testing.assert_allclose([r["end_s"] for r in rows], expected[1:], atol=1e-9, err_msg=ep)
        assert [r["subtask_index"] for r in rows] == list(range(k))


def test_label_studio_regions_report_their_own_line(dataset, tmp_path):
    cfg, layout, _ = dataset
    doc = json.loads((SAMPLES / "label_studio_export.json").read_text())
    doc[0]["annotations"][0]["result"][4]["value"]["timelinelabels"] = ["open the middle drawr"]
    path = tmp_path / "ls.json"
    text = json.dumps(doc, indent=2)
    path.write_text(text)
    (problem,) = problems_of(cfg, layout, [path])
    # the line of the range object of region 4: find it in the text independently of the parser
    needle = '"start": 101'
    line = text[: text.index(needle)].count("\n")  # the range's "{" is on the line before its first key
    assert problem.startswith(f"{path}:{line}: ")
    assert "did you mean 'open the middle drawer'?" in problem


def at(row: int, col: int, value=None, shift: float = 0.0):
    """An edit of one CSV field: set it to `value`, or shift its time by `shift` seconds."""

    def edit(rows):
        rows[row][col] = value if value is not None else f"{float(rows[row][col]) + shift:.3f}"

    return edit


@pytest.mark.parametrize(
    "edit, expected",
    [
        (at(3, 2, "0.500"), "reversed or empty segment"),
        (at(4, 1, shift=-0.05), "overlaps the segment on line 5"),
        (at(4, 1, shift=+0.05), "gap of 0.050 s"),
        (at(-1, 2, "3.500"), "out-of-range end 3.500 s"),
        (at(0, 1, "-0.500"), "out-of-range start"),
        (at(2, 3, "put the gren ball in the top drawr"),
         "'put the gren ball in the top drawr'; did you mean 'put the green ball in the top drawer'?"),
        (at(2, 3, "dance"), "unknown instruction 'dance'"),
        (at(5, 1, "abc"), "start_s 'abc' is not a finite number"),
        (at(5, 2, "nan"), "end_s 'nan' is not a finite number"),
        (at(5, 3, ""), "empty field(s) ['instruction']"),
        (lambda rows: rows[6].__setitem__(3, rows[5][3]), "annotated twice (also line 7)"),
    ],
)  # fmt: skip
def test_each_bad_csv_row_is_reported_with_file_and_line(dataset, tmp_path, edit, expected):
    cfg, layout, syn = dataset
    rows = rows_of(syn, cfg, syn.episodes[0])
    edit(rows)
    path = write_rows(tmp_path / "bad.csv", rows)
    problems = problems_of(cfg, layout, [path])
    assert any(expected in p for p in problems), problems
    assert all(p.startswith(f"{path}:") for p in problems), problems
    hit = next(p for p in problems if expected in p)
    assert hit.split(":")[1].isdigit() or expected.startswith("missing"), hit  # carries a line number


def test_missing_and_out_of_order_subtasks(dataset, tmp_path):
    cfg, layout, syn = dataset
    rows = rows_of(syn, cfg, syn.episodes[0])
    # drop subtask #6 (its time goes to #5), swap the instructions of #8 and #9
    rows[4][2] = rows[5][2]
    del rows[5]
    rows[6][3], rows[7][3] = rows[7][3], rows[6][3]
    problems = problems_of(cfg, layout, [write_rows(tmp_path / "a.csv", rows)])
    text = "\n".join(problems)
    assert "missing subtask 'pick up the red ball' (#6)" in text
    assert "a.csv:9: episode balls_000: subtask 'close the middle drawer' (#8) comes after" in text


def test_prefix_of_subtasks_is_accepted_when_not_all_are_required(dataset, tmp_path):
    cfg, layout, syn = dataset
    rows = rows_of(syn, cfg, syn.episodes[0])[:5]
    rows[-1][2] = f"{syn.duration_s:.3f}"
    path = write_rows(tmp_path / "prefix.csv", rows)
    assert any("missing subtask" in p for p in problems_of(cfg, layout, [path]))
    acfg = {**cfg["data"]["annotate"], "require_every_episode": False, "require_all_subtasks": False}
    table = import_annotations([path], cfg["task"]["subtasks"], read_episodes(layout.episodes_path), acfg)
    assert table["subtask_index"].to_pylist() == [0, 1, 2, 3, 4]
    # an episode the recording marks unsuccessful needs only a prefix, even when all are required
    episodes = read_episodes(layout.episodes_path)
    episodes[syn.episodes[0]]["success"] = False
    acfg = {**cfg["data"]["annotate"], "require_every_episode": False}
    assert import_annotations([path], cfg["task"]["subtasks"], episodes, acfg).num_rows == 5


def test_unknown_episode_gets_a_suggestion_and_headers_must_name_the_unit(dataset, tmp_path):
    cfg, layout, syn = dataset
    rows = [["balls_0001", *r[1:]] for r in rows_of(syn, cfg, syn.episodes[0])]
    (p,) = problems_of(cfg, layout, [write_rows(tmp_path / "ep.csv", rows)])
    assert p.startswith(f"{tmp_path / 'ep.csv'}:2: unknown episode 'balls_0001'") and "did you mean" in p
    (p,) = problems_of(cfg, layout, [write_rows(tmp_path / "h.csv", rows, "episode,start,end,instruction")])
    assert ":1: header must be episode,start_s,end_s,instruction or episode,start_frame,end_frame" in p


def test_all_problems_are_collected_and_nothing_is_written(dataset, tmp_path):
    cfg, layout, syn = dataset
    import_for_config(cfg)  # a good import first: it must survive the bad one
    before = layout.annotations_path.read_bytes()
    bad = layout.raw_dir / f"{syn.episodes[1]}.annotations.csv"
    rows = rows_of(syn, cfg, syn.episodes[1])
    rows[1][3] = "pick up the grean ball"
    rows[8][1] = "9.000"
    write_rows(bad, rows)
    (layout.raw_dir / f"{syn.episodes[2]}.annotations.csv").unlink()
    with pytest.raises(AnnotationError) as err:
        import_for_config(cfg)
    msg = str(err.value)
    assert f"{bad}:3: episode {syn.episodes[1]}: unknown instruction" in msg
    assert f"{bad}:10: episode {syn.episodes[1]}: reversed or empty segment" in msg
    assert f"episode {syn.episodes[2]} has no annotations" in msg
    assert "nothing was imported" in msg
    assert layout.annotations_path.read_bytes() == before
    assert not list(layout.processed_dir.glob(".*tmp"))


def test_episode_in_two_files_and_label_studio_task_problems(dataset, tmp_path):
    cfg, layout, syn = dataset
    csv_file = write_rows(tmp_path / "b.csv", rows_of(syn, cfg, "balls_002"))
    problems = problems_of(cfg, layout, [SAMPLES / "label_studio_export.json", csv_file])
    assert any("episode balls_002 is annotated in" in p for p in problems), problems
    doc = json.loads((SAMPLES / "label_studio_export.json").read_text())
    doc[0]["annotations"].append(doc[0]["annotations"][0])
    doc[1]["annotations"][0]["result"][0]["value"]["ranges"][0]["start"] = 0
    path = tmp_path / "ls.json"
    path.write_text(json.dumps(doc, indent=1))
    text = "\n".join(problems_of(cfg, layout, [path]))
    assert "has 2 non-cancelled annotations" in text
    assert "Label Studio frames start at 1" in text
    path.write_text('[{"data": {"video": "x.mp4"},\n  "annotations": [}]')
    (p,) = problems_of(cfg, layout, [path])
    assert p.startswith(f"{path}:2: not valid JSON")


def test_instructions_match_by_name_case_and_spacing(dataset, tmp_path):
    cfg, layout, syn = dataset
    rows = rows_of(syn, cfg, syn.episodes[0])
    rows[0][3] = "Open  the Top drawer."
    rows[1][3] = cfg["task"]["subtasks"][1]["name"]
    table = run_import(cfg, layout, [write_rows(tmp_path / "ok.csv", rows)])
    assert table["instruction"].to_pylist()[:2] == [s["instruction"] for s in cfg["task"]["subtasks"][:2]]


def test_annotate_flow_writes_annotations_and_labels(prefect_harness, dataset):
    cfg, layout, syn = dataset
    flows = load_flow("annotate")
    out = flows.annotate_flow(cfg)
    assert Path(out["annotations"]) == layout.annotations_path
    labels = pq.read_table(out["labels"])
    assert labels.num_rows == len(syn.episodes) * int(syn.duration_s * syn.camera_rate_hz)
    first = labels.filter(pc.field("episode_id") == syn.episodes[0])
    assert first["subtask_index"][0].as_py() == 0 and first["spr"][0].as_py() == 0.0
    assert first["subtask_index"][-1].as_py() == len(cfg["task"]["subtasks"]) - 1
    assert max(first["spr_bin"].to_pylist()) == cfg["data"]["labels"]["n_spr_bins"] - 1


def test_annotate_flow_fails_on_a_bad_file_and_names_it(prefect_harness, dataset):
    cfg, layout, syn = dataset
    bad = layout.raw_dir / f"{syn.episodes[0]}.annotations.csv"
    shutil.copy(bad, bad.with_suffix(".bak"))
    text = bad.read_text().replace("pick up the red ball", "pick up the rde ball")
    bad.write_text(text)
    flows = load_flow("annotate")
    state = flows.annotate_flow(cfg, return_state=True)
    assert state.is_failed()
    with pytest.raises(AnnotationError, match="did you mean 'pick up the red ball'"):
        state.result()
    assert not layout.annotations_path.exists()


def _seconds_export(episode: str, subtasks, boundaries, region_times=None) -> list:
    """A Label Studio export in the older seconds template (value.start / value.end with value.labels)."""
    result = []
    for i, s in enumerate(subtasks):
        start, end = (region_times or {}).get(i, (float(boundaries[i]), float(boundaries[i + 1])))
        result.append({"value": {"start": start, "end": end, "labels": [s["instruction"]]}, "type": "labels"})
    return [{"data": {"episode": episode}, "annotations": [{"result": result}]}]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "1.5", None])
def test_label_studio_times_that_are_not_finite_are_named(dataset, tmp_path, bad):
    cfg, layout, syn = dataset
    ep = syn.episodes[0]
    doc = _seconds_export(ep, cfg["task"]["subtasks"], syn.boundaries[ep], {3: (float(syn.boundaries[ep][3]), bad)})
    path = tmp_path / "seconds.json"
    path.write_text(json.dumps(doc, indent=1))  # json writes NaN / Infinity, which its reader accepts
    (problem,) = problems_of(cfg, layout, [path])  # once: not again as the gap it leaves
    assert problem.startswith(f"{path}:39: ") and "must be finite numbers of seconds" in problem
    # the same export with finite times imports: only the bad value was refused
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_seconds_export(ep, cfg["task"]["subtasks"], syn.boundaries[ep])))
    assert run_import(cfg, layout, [good]).num_rows == len(cfg["task"]["subtasks"])


def test_label_studio_frame_ranges_with_nan_are_named(dataset, tmp_path):
    cfg, layout, _ = dataset
    doc = json.loads((SAMPLES / "label_studio_export.json").read_text())
    doc[0]["annotations"][0]["result"][2]["value"]["ranges"][0]["end"] = float("nan")
    path = tmp_path / "ls.json"
    path.write_text(json.dumps(doc, indent=1))
    (problem,) = problems_of(cfg, layout, [path])
    assert "range needs integer start and end frames" in problem and "nan" in problem


def test_label_studio_region_with_an_unknown_label_key_is_named(dataset, tmp_path):
    cfg, layout, _ = dataset
    doc = json.loads((SAMPLES / "label_studio_export.json").read_text())
    value = doc[0]["annotations"][0]["result"][1]["value"]
    value["label"] = value.pop("timelinelabels")  # a hand-edited export: "label" for "timelinelabels"
    path = tmp_path / "ls.json"
    text = json.dumps(doc, indent=2)
    path.write_text(text)
    (problem,) = problems_of(cfg, layout, [path])
    assert problem.startswith(f"{path}:") and "no 'timelinelabels'" in problem and "label, ranges" in problem
    # a region of another control (a comment) is still not a segment, and not a problem
    doc = json.loads((SAMPLES / "label_studio_export.json").read_text())
    doc[0]["annotations"][0]["result"].append({"value": {"text": ["looks fine"]}, "type": "textarea"})
    path.write_text(json.dumps(doc, indent=2))
    assert run_import(cfg, layout, [path]).num_rows > 0


def test_an_episode_that_failed_to_convert_is_named_as_such(dataset, tmp_path):
    """One bad MCAP: the annotate stage says the episode failed to convert and why, not "did you mean"."""
    from bihil.atomic import atomic_write_text
    from bihil.data.convert import failures_path

    cfg, layout, syn = dataset
    ep = syn.episodes[-1]
    csv_path = layout.raw_dir / f"{ep}.annotations.csv"
    # the episode's recording is there but not in the episode table: its conversion failed
    table = pq.read_table(layout.episodes_path)
    keep = [i for i, e in enumerate(table["episode_id"].to_pylist()) if e != ep]
    pq.write_table(table.take(keep), layout.episodes_path)
    layout.mcap_path(ep).write_bytes(b"\x89MCAP0\r\n truncated")
    why = f"{layout.mcap_path(ep)}: not a readable MCAP file (truncated)"
    atomic_write_text(failures_path(layout), json.dumps({layout.mcap_path(ep).name: why}))
    with pytest.raises(AnnotationError) as err:
        import_for_config(cfg)
    msg = str(err.value)
    assert f"{csv_path}:2: episode {ep} is not in {layout.episodes_path}: its recording failed to convert" in msg
    assert why in msg and "did you mean" not in msg
    # no record of the failure (convert not run since): it says the recording has not been converted yet
    failures_path(layout).unlink()
    with pytest.raises(AnnotationError, match=f"episode {ep} is not in .*has not been converted yet"):
        import_for_config(cfg)
