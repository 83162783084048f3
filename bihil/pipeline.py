"""The full pipeline's stage graph and its cache: which stages run, in which order, and which can be skipped.

A stage's fingerprint is a hash of what decides its outputs: the config sections it reads, the content of
the files it reads (its inputs) and the source of the code that computes it: its flow file and every module
that file imports, found in the package's import graph (bihil/stage_code.py). After a stage completes, a
*stage record* is written beside its outputs (`<pipeline.record_dir>/<stage id>.json`): the fingerprint,
the digest of its outputs, its report and wall time. A later pipeline run skips a stage when the record's
fingerprint equals the current one and its outputs still hash to what was recorded; anything else reruns
it (and only then the stages whose inputs that changes). A failed stage writes no record, so a re-run
retries it without redoing the stages before it.

File content hashes are cached in the records by (size, mtime): an unchanged file is not read again.
Pure library code: `flows/pipeline.py` drives it inside Prefect."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any

from bihil import variants
from bihil.atomic import atomic_write_text
from bihil.config.eval import EVALUATE_ONLY_FIELDS
from bihil.config.pipeline import STAGE_NAMES
from bihil.config.runtime import NEUTRAL_KEYS
from bihil.data.layout import DatasetLayout
from bihil.paths import resolve
from bihil.runs_layout import RunsLayout
from bihil.stage_code import ImportGraph, StageCode
from bihil.stage_code import stage_code as derive_stage_code

TRAINING_STAGE_NAMES = ("train_high", "train_low")  # stages that train one variant each, independent of each other
# Stages whose output dir a retry resumes (kept for the same fingerprint, removed for another).
RUN_DIR_STAGE_NAMES = (*TRAINING_STAGE_NAMES, "aggregate")
RECORD_FORMAT = 2  # bump when the stage record's layout changes (old records then count as absent)
RUN_DIR_MARKER = ".pipeline_fingerprint"  # in a training run dir: the fingerprint it was trained for


class PipelineError(RuntimeError):
    pass


@dataclass(frozen=True)
class StageSpec:
    name: str  # also the switch in `pipeline.stages`
    flow_file: str  # flows/<name>.py, relative to the project root
    entry: str  # the function in flow_file the pipeline calls: entry(cfg), or entry(cfg, variant) per variant
    sections: tuple[str, ...]  # dotted config keys the stage reads
    inputs: Callable[[Mapping[str, Any], str | None], list[Path]]  # files / folders it reads
    outputs: Callable[[Mapping[str, Any], str | None], list[Path]]  # files / folders it writes
    record_root: Callable[[Mapping[str, Any]], Path]  # where its stage records go
    # Whether the code its flow file runs is part of its fingerprint (bihil/stage_code.py): all but `record`.
    hash_code: bool = True


@dataclass(frozen=True)
class Stage:
    spec: StageSpec
    variant: str | None = None
    candidate: int = 0  # train_low: which training run of the variant (low.select.candidates)

    @property
    def id(self) -> str:
        base = f"{self.spec.name}.{self.variant}" if self.variant else self.spec.name
        return f"{base}.candidate{self.candidate}" if self.candidate else base

    @property
    def name(self) -> str:
        return self.spec.name


# --- where each stage reads and writes (docs/contracts.md) ---


def _layout(cfg: Mapping[str, Any]) -> DatasetLayout:
    return DatasetLayout.from_config(cfg)


def _runs(cfg: Mapping[str, Any]) -> RunsLayout:
    return RunsLayout.from_config(cfg)


def _runs_task_dir(cfg: Mapping[str, Any]) -> Path:
    return _runs(cfg).task_dir


def _encoders_dir(cfg: Mapping[str, Any]) -> Path:
    model_dir = cfg["embed"].get("model_dir") or ""
    return resolve(model_dir) if model_dir else resolve(cfg["paths"]["processed_dir"]) / "encoders"


def _annotation_sources(cfg: Mapping[str, Any]) -> list[Path]:
    from bihil.data.annotations import source_files

    return source_files(_layout(cfg), list(cfg["data"]["annotate"]["sources"]))


def _train_run_dir(cfg: Mapping[str, Any], level: str, variant: str) -> Path:
    return _runs(cfg).train_dir(level, variant)


def _candidate_dirs(cfg: Mapping[str, Any], variant: str) -> list[Path]:
    """Every training run of a low-level variant (`low.select.candidates`)."""
    return [_runs(cfg).low_candidate_dir(variant, k) for k in range(int(cfg["low"]["select"]["candidates"]))]


def _low_dirs(cfg: Mapping[str, Any], variant: str) -> list[Path]:
    """What reads a low-level variant reads: its training runs, and with several the select_low stage's choice."""
    dirs = _candidate_dirs(cfg, variant)
    return [*dirs, _runs(cfg).select_dir(variant)] if len(dirs) > 1 else dirs


def _eval_train_dirs(cfg: Mapping[str, Any]) -> list[Path]:
    high, low = training_variants(cfg)
    dirs = [_train_run_dir(cfg, "high", v) for v in high] + [d for v in low for d in _low_dirs(cfg, v)]
    if int(cfg["aggregate"]["rounds"]) > 0:  # the evaluation reads the aggregated high levels then
        dirs += [_aggregate_dir(cfg, v) for v in high]
    return dirs


def _aggregate_dir(cfg: Mapping[str, Any], variant: str) -> Path:
    return _runs(cfg).aggregate_dir(variant)


def _aggregate_inputs(cfg: Mapping[str, Any], variant: str) -> list[Path]:
    """The system's trained levels, the dataset the high level trains on, the frozen encoders."""
    from bihil.aggregate.rounds import aggregation_systems

    low = variants.get_system(aggregation_systems(cfg)[variant]).low
    layout = _layout(cfg)
    return [
        _train_run_dir(cfg, "high", variant), *_low_dirs(cfg, str(low)), layout.episodes_path,
        layout.processed_dir / "labels.parquet", layout.dabi_dir, layout.processed_dir / "embeddings",
        _encoders_dir(cfg),
    ]  # fmt: skip


def _raw_root(cfg: Mapping[str, Any]) -> Path:
    return _layout(cfg).raw_dir


def _processed_root(cfg: Mapping[str, Any]) -> Path:
    return _layout(cfg).processed_dir


SPECS: dict[str, StageSpec] = {
    s.name: s
    for s in (
        # Recordings are data: an edit to the code does not re-record them by itself (hash_code=False). When
        # the stage runs, the recorder redoes only the episodes whose key changed (bihil.record.recorder).
        StageSpec(
            "record", "flows/record.py", "run", ("task", "sim", "seed", "n_episodes", "paths.raw_dir"),
            lambda c, v: [], lambda c, v: [_layout(c).raw_dir], _raw_root, hash_code=False,
        ),
        StageSpec(
            "convert", "flows/convert.py", "run", ("convert", "task.name", "paths.raw_dir", "paths.processed_dir"),
            lambda c, v: _layout(c).mcap_files(),
            lambda c, v: [_layout(c).episodes_path, _layout(c).joints_dir, _layout(c).frames_dir],
            _processed_root,
        ),
        StageSpec(
            "annotate", "flows/annotate.py", "annotate_flow",
            ("data.annotate", "data.labels", "task.subtasks", "task.name"),
            lambda c, v: [_layout(c).episodes_path, _layout(c).frames_dir, *_annotation_sources(c)],
            lambda c, v: [_layout(c).annotations_path, _layout(c).processed_dir / "labels.parquet"],
            _processed_root,
        ),
        StageSpec(
            "augment", "flows/augment.py", "augment_flow", ("data.dabi", "data.split", "data.labels", "seed"),
            lambda c, v: [
                _layout(c).episodes_path, _layout(c).joints_dir, _layout(c).frames_dir, _layout(c).annotations_path
            ],
            lambda c, v: [_layout(c).dabi_dir],
            _processed_root,
        ),
        StageSpec(
            "embed", "flows/embed.py", "embed_flow", ("embed", "task.subtasks", "paths.processed_dir"),
            lambda c, v: [_layout(c).frames_dir],
            lambda c, v: [_layout(c).processed_dir / "embeddings", _encoders_dir(c)],
            _processed_root,
        ),
        StageSpec(
            "train_high", "flows/train.py", "train_high_flow",
            ("high", "train", "seed", "task.subtasks", "embed.image", "embed.text", "embed.frame_stride",
             "paths.runs_dir"),
            lambda c, v: [
                _layout(c).episodes_path, _layout(c).processed_dir / "labels.parquet", _layout(c).dabi_dir,
                _layout(c).processed_dir / "embeddings",
                # the follower's state at the frames' times (high.state_quantities)
                *([_layout(c).joints_dir, _layout(c).frames_dir] if c["high"].get("state_quantities") else []),
            ],
            lambda c, v: [_train_run_dir(c, "high", str(v))],
            _runs_task_dir,
        ),
        StageSpec(
            "train_low", "flows/train.py", "train_low_flow",
            ("low", "train", "seed", "embed.text", "data.labels", "paths.runs_dir"),
            lambda c, v: [
                _layout(c).episodes_path, _layout(c).dabi_dir, _layout(c).frames_dir,
                _layout(c).processed_dir / "embeddings",
            ],
            lambda c, v: [_runs(c).low_candidate_dir(str(v), int(c["low"]["candidate"]))],
            _runs_task_dir,
        ),
        # Closed-loop choice among a low level's training runs (runs only with low.select.candidates > 1).
        StageSpec(
            "select_low", "flows/select_low.py", "select_low_stage",
            ("low", "train.seed", "eval", "sim", "task", "embed", "seed"),
            lambda c, v: [
                *_candidate_dirs(c, str(v)), _encoders_dir(c), _layout(c).processed_dir / "embeddings",
            ],
            lambda c, v: [_runs(c).select_dir(str(v))],
            _runs_task_dir,
        ),
        # Rollouts of the trained system and the high level retrained on them (runs only with aggregate.rounds > 0).
        StageSpec(
            "aggregate", "flows/aggregate.py", "aggregate_stage",
            ("aggregate", "eval", "high", "low", "train", "sim", "task", "embed", "seed", "paths.runs_dir"),
            lambda c, v: _aggregate_inputs(c, str(v)),
            lambda c, v: [_aggregate_dir(c, str(v))],
            _runs_task_dir,
        ),
        StageSpec(
            "evaluate", "flows/evaluate.py", "run",
            ("eval", "aggregate", "high", "low", "sim", "task", "embed", "seed"),
            lambda c, v: [*_eval_train_dirs(c), _encoders_dir(c), _layout(c).processed_dir / "embeddings"],
            lambda c, v: [_runs(c).eval_dir()],
            _runs_task_dir,
        ),
    )
}  # fmt: skip
assert tuple(SPECS) == STAGE_NAMES, "bihil/config/pipeline.py STAGE_NAMES and SPECS disagree"


def training_variants(cfg: Mapping[str, Any]) -> tuple[list[str], list[str]]:
    """(high-level, low-level) variants the systems in `eval.variants` need (bihil/variants.py)."""
    return variants.training_variants(cfg["eval"]["variants"])


def plan(cfg: Mapping[str, Any]) -> list[Stage]:
    """Every stage in pipeline order, training expanded to one stage per variant."""
    elsewhere = [f"eval.{k}={cfg['eval'][k]}" for k in EVALUATE_ONLY_FIELDS if cfg["eval"].get(k) not in (None, "", [])]
    if elsewhere:
        raise PipelineError(
            f"{', '.join(elsewhere)}: the pipeline evaluates the models it trains under paths.runs_dir; to evaluate "
            "models from another runs directory, run flows/evaluate.py with these overrides"
        )
    high, low = training_variants(cfg)
    out: list[Stage] = []
    for name in STAGE_NAMES:
        if name == "train_high":
            out += [Stage(SPECS[name], v) for v in high]
        elif name == "train_low":
            n = int(cfg["low"]["select"]["candidates"])
            out += [Stage(SPECS[name], v, k) for v in low for k in range(n)]
        elif name == "select_low":
            out += [Stage(SPECS[name], v) for v in low]
        elif name == "aggregate":  # every trained high level, so the systems compare like for like
            out += [Stage(SPECS[name], v) for v in high]
        else:
            out.append(Stage(SPECS[name]))
    return out


def switched_off(cfg: Mapping[str, Any], stage: Stage) -> str:
    """Why the pipeline skips a stage ('' when it does not): its switch, or no aggregation rounds."""
    if not cfg["pipeline"]["stages"][stage.name]:
        return f"pipeline.stages.{stage.name}=false"
    if stage.name == "aggregate" and int(cfg["aggregate"]["rounds"]) == 0:
        return "aggregate.rounds=0"
    if stage.name == "select_low" and int(cfg["low"]["select"]["candidates"]) <= 1:
        return "low.select.candidates=1"
    return ""


def check_force(cfg: Mapping[str, Any], stages: Iterable[Stage]) -> set[str]:
    """`pipeline.force` as a set of stage names / ids; an unknown one is an error naming it."""
    known = {s.id for s in stages} | set(STAGE_NAMES)
    force = set(cfg["pipeline"]["force"])
    bad = sorted(force - known)
    if bad:
        raise PipelineError(f"pipeline.force: unknown stage(s) {bad}; known: {sorted(known)}")
    return force


def is_forced(stage: Stage, force: set[str]) -> bool:
    return stage.id in force or stage.name in force


# --- fingerprints ---


def _get_dotted(cfg: Mapping[str, Any], dotted: str) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise PipelineError(f"stage config: the config has no key {dotted!r} (bihil/pipeline.py SPECS)")
        node = node[part]
    return node


def _drop(tree: dict[str, Any], dotted: str) -> None:
    head, _, rest = dotted.partition(".")
    if head in tree:
        if rest and isinstance(tree[head], dict):
            _drop(tree[head], rest)
        elif not rest:
            del tree[head]


def stage_config(cfg: Mapping[str, Any], stage: Stage) -> dict[str, Any]:
    """The part of the config the stage reads, with its variant applied (and the keys that pick or list
    other variants removed, so another variant's change does not rerun this one)."""
    cfg = variant_config(cfg, stage)
    out = {key: json.loads(json.dumps(_get_dotted(cfg, key), default=str)) for key in stage.spec.sections}
    for key in NEUTRAL_KEYS:
        head, _, rest = key.partition(".")
        if head in out and rest:
            _drop(out[head], rest)
    if stage.name == "train_low":  # a training run is the same whatever the choice among runs does after it
        _drop(out["low"], "variants")
        _drop(out["low"], "select")
    if stage.name == "select_low":  # nor is the choice changed by what the evaluation compares or films
        _drop(out["low"], "variants")
        for key in ("variants", "trials_per_configuration", "configurations", "seed_stream", "video", "low_candidate"):
            _drop(out["eval"], key)
    if stage.name == "evaluate":  # the variant lists are what evaluate does; the per-level ones are not
        _drop(out["low"], "variants")
    if stage.name == "aggregate":  # which systems are compared: not what one variant's rounds do
        _drop(out["low"], "variants")
        # Nor which trials the evaluation runs: those keys only name seeds that the rollouts must not share,
        # and the evaluation's trial plan refuses a rollout's seed itself. More trials, or other seeds, do
        # not roll the systems out again.
        for key in ("variants", "trials_per_configuration", "configurations", "seed_stream", "video"):
            _drop(out["eval"], key)
    return out


def variant_config(cfg: Mapping[str, Any], stage: Stage) -> dict[str, Any]:
    """The config a training stage runs with: its variant selected."""
    if stage.name == "train_high" and stage.variant:
        from bihil.policy.high_level import with_variant

        return with_variant(dict(cfg), stage.variant)
    if stage.name == "train_low" and stage.variant:
        return {**cfg, "low": {**cfg["low"], "variant": stage.variant, "candidate": stage.candidate}}
    if stage.name == "select_low" and stage.variant:
        return {**cfg, "low": {**cfg["low"], "variant": stage.variant}}
    return dict(cfg)


_graph: ImportGraph | None = None  # the package's import graph, built once per pipeline run (clear_code_cache)
_code_cache: dict[tuple[str, str], StageCode] = {}


def stage_code(cfg: Mapping[str, Any], stage: Stage) -> StageCode | None:
    """The source files the stage's flow file runs and their hashes (bihil/stage_code.py), or None for a stage
    whose code is not part of its fingerprint. The task's simulation module is loaded by its name in the
    config, so it is added where the module that loads it is imported."""
    global _graph
    if not stage.spec.hash_code:
        return None
    if _graph is None:
        _graph = ImportGraph()
    sim_module = str(cfg["task"]["sim_module"])
    key = (stage.spec.flow_file, sim_module)
    if key not in _code_cache:
        _code_cache[key] = derive_stage_code(stage.spec.flow_file, _graph, {"bihil.sim.task": [sim_module]})
    return _code_cache[key]


def clear_code_cache() -> None:
    """Forget the import graph and the source hashes: a served process runs many pipelines, and the sources
    may change between them."""
    global _graph
    _graph = None
    _code_cache.clear()


def _file_sha256(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _files_under(path: Path) -> list[Path]:
    """A file, or every file below a folder; dot-names (temporaries, stage records) left out."""
    if path.is_file():
        return [path]
    if not path.is_dir():
        return []
    return sorted(
        f for f in path.rglob("*") if f.is_file() and not any(p.startswith(".") for p in f.relative_to(path).parts)
    )


@dataclass
class Digest:
    value: str
    files: dict[str, list[Any]]  # path -> [size, mtime_ns, sha256]: the hash cache for the next run


def digest_paths(paths: Iterable[Path], cache: Mapping[str, list[Any]] | None = None) -> Digest:
    """A digest of the content of `paths` (files or folders). A file whose size and mtime match `cache` is
    not read again. A missing path is part of the digest (so creating it later changes the digest)."""
    cache = cache or {}
    files: dict[str, list[Any]] = {}
    items: list[tuple[str, str]] = []
    for root in paths:
        root = Path(root)
        if not root.exists():
            items.append((str(root), "missing"))
            continue
        for f in _files_under(root):
            st = f.stat()
            key = str(f)
            old = cache.get(key)
            sha = old[2] if old and old[0] == st.st_size and old[1] == st.st_mtime_ns else _file_sha256(f)
            files[key] = [st.st_size, st.st_mtime_ns, sha]
            items.append((key, sha))
    value = hashlib.sha256(json.dumps(sorted(items)).encode()).hexdigest()
    return Digest(value, files)


@dataclass
class Fingerprint:
    value: str
    parts: dict[str, Any]  # what went into it (config sections, input digest, code digest, version)
    inputs: Digest


def fingerprint(cfg: Mapping[str, Any], stage: Stage, cache: Mapping[str, list[Any]] | None = None) -> Fingerprint:
    inputs = digest_paths(stage.spec.inputs(variant_config(cfg, stage), stage.variant), cache)
    code = stage_code(cfg, stage)
    parts = {
        "stage": stage.id,
        "config": stage_config(cfg, stage),
        "inputs": inputs.value,
        "code": code.digest if code else "",
        "code_files": code.digests if code else {},  # which file changed, for explain()
        "version": version("bihil"),
    }
    value = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()
    return Fingerprint(value, parts, inputs)


def explain(old: Mapping[str, Any] | None, new: Mapping[str, Any]) -> str:
    """Why a stage reruns: the changed config keys, or 'inputs changed', 'code changed', 'no record'."""
    if not old:
        return "no earlier record"
    from bihil.tracking import flatten

    reasons = []
    a, b = flatten(old.get("config", {})), flatten(new.get("config", {}))
    changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if changed:
        shown = ", ".join(changed[:5]) + (f" (+{len(changed) - 5} more)" if len(changed) > 5 else "")
        reasons.append(f"config changed: {shown}")
    if old.get("inputs") != new.get("inputs"):
        reasons.append("inputs changed")
    if old.get("code") != new.get("code"):
        a, b = old.get("code_files") or {}, new.get("code_files") or {}
        files = sorted(f for f in set(a) | set(b) if a.get(f) != b.get(f))
        shown = ", ".join(files[:3]) + (f" (+{len(files) - 3} more)" if len(files) > 3 else "")
        reasons.append(f"code changed: {shown}" if files else "code changed")
    if old.get("version") != new.get("version"):
        reasons.append("version changed")
    return "; ".join(reasons) or "fingerprint changed"


# --- stage records ---


def record_path(cfg: Mapping[str, Any], stage: Stage) -> Path:
    return stage.spec.record_root(cfg) / cfg["pipeline"]["record_dir"] / f"{stage.id}.json"


def read_record(cfg: Mapping[str, Any], stage: Stage) -> dict[str, Any] | None:
    """The stage's record, or None when there is none (or it is unreadable / of an older format: a
    record that cannot be trusted means the stage reruns, it never fails the pipeline)."""
    path = record_path(cfg, stage)
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("format") == RECORD_FORMAT else None


def outputs_digest(cfg: Mapping[str, Any], stage: Stage, cache: Mapping[str, list[Any]] | None = None) -> Digest:
    return digest_paths(stage.spec.outputs(variant_config(cfg, stage), stage.variant), cache)


@dataclass
class CacheCheck:
    cached: bool
    fingerprint: Fingerprint
    record: dict[str, Any] | None
    reason: str  # why it reruns, or "unchanged"
    outputs: Digest | None = None  # the current outputs' digest when they were checked


def check(
    cfg: Mapping[str, Any], stage: Stage, force: set[str], hashes: dict[str, list[Any]] | None = None
) -> CacheCheck:
    """Whether the stage can be skipped: same fingerprint as its record and outputs as recorded.
    `hashes` is the pipeline run's shared hash cache (updated here), so a file read by several stages is
    hashed once."""
    hashes = {} if hashes is None else hashes
    rec = read_record(cfg, stage)
    fp = fingerprint(cfg, stage, {**(rec or {}).get("input_files", {}), **hashes})
    hashes.update(fp.inputs.files)
    if not cfg["pipeline"]["cache"]:
        return CacheCheck(False, fp, rec, "pipeline.cache=false")
    if is_forced(stage, force):
        return CacheCheck(False, fp, rec, "in pipeline.force")
    if rec is None:
        return CacheCheck(False, fp, rec, "no earlier record")
    if rec["fingerprint"] != fp.value:
        return CacheCheck(False, fp, rec, explain(rec.get("parts"), fp.parts))
    out = outputs_digest(cfg, stage, {**rec.get("output_files", {}), **hashes})
    hashes.update(out.files)
    if out.value != rec["output_digest"]:
        return CacheCheck(False, fp, rec, "outputs changed or missing since the last run", out)
    return CacheCheck(True, fp, rec, "unchanged", out)


def write_record(
    cfg: Mapping[str, Any],
    stage: Stage,
    fp: Fingerprint,
    report: Any,
    wall_s: float,
    extra: Mapping[str, Any] | None = None,
    hashes: dict[str, list[Any]] | None = None,
) -> dict[str, Any]:
    """After the stage completed: its outputs' digest, fingerprint and report, written atomically."""
    out = outputs_digest(cfg, stage)  # freshly hashed: the stage just wrote these files
    if hashes is not None:
        hashes.update(out.files)
    rec = {
        "format": RECORD_FORMAT,
        "stage": stage.id,
        "fingerprint": fp.value,
        "parts": fp.parts,
        "output_digest": out.value,
        "input_files": fp.inputs.files,
        "output_files": out.files,
        "wall_s": round(wall_s, 3),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "report": json.loads(json.dumps(report, default=str)),
        **(extra or {}),
    }
    atomic_write_text(record_path(cfg, stage), json.dumps(rec, indent=1))
    return rec


def prepare_run_dir(cfg: Mapping[str, Any], stage: Stage, fp: Fingerprint) -> str | None:
    """Before a training (or aggregate) stage runs: a run dir trained for another fingerprint is removed (training would
    otherwise resume it with the old config); one for this fingerprint is kept, so a retried stage resumes
    from its last checkpoint. Returns what was done, for the log (None: nothing)."""
    if stage.name not in RUN_DIR_STAGE_NAMES:
        return None
    (run_dir,) = stage.spec.outputs(variant_config(cfg, stage), stage.variant)
    key = run_dir_key(stage, fp)
    marker = run_dir / RUN_DIR_MARKER
    note = None
    if run_dir.exists():
        old = marker.read_text().strip() if marker.is_file() else ""
        if old != key:
            shutil.rmtree(run_dir)
            note = f"removed {run_dir}: trained for {'another config' if old else 'an unknown config'}"
        else:
            note = f"resuming {run_dir} (same fingerprint)"
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(marker, key)
    return note


def run_dir_key(stage: Stage, fp: Fingerprint) -> str:
    """What a kept run dir must have been made for: the stage's fingerprint, except that the aggregate
    stage's leaves out `aggregate.rounds` (round r depends on rounds 1..r only, so one more round keeps the
    rounds already done)."""
    if stage.name != "aggregate":
        return fp.value
    parts = json.loads(json.dumps(fp.parts))
    parts["config"]["aggregate"].pop("rounds", None)
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


@dataclass
class StageOutcome:
    """One stage's line in the pipeline's report."""

    id: str
    status: str  # ran | cached | disabled | failed
    wall_s: float = 0.0
    reason: str = ""
    fingerprint: str = ""
    report: Any = None
    record: str = ""  # the stage record's path
    mlflow_run_id: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
