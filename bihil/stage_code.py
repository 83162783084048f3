"""The source code a stage runs, derived from its entry point: the stage's flow file, the flow files it imports,
and every `bihil` module those import, directly or through other modules.

The import graph is grimp's graph of the `bihil` package. grimp reads every import statement in a module,
those inside functions included (most of this project's imports are there, so that a flow's command line starts
fast), so the closure holds every module a stage can execute. Importing a module also runs its parent packages'
`__init__.py`, so those are in the closure too. A stage's code digest is a hash of the closure's files: an edit
to any of them reruns the stage, an edit anywhere else does not (tests/test_stage_code.py).

A module imported by a name from the config (`importlib.import_module`) is invisible to the graph: the one the
package has, the task's simulation module (`task.sim_module`, loaded by `bihil.sim.task.load_task_module`), is
given to `stage_code` as `dynamic`, and is in a stage's code when the module that loads it is. (The pipeline flow
imports the stage flows by file: those are the entry points here.)"""

from __future__ import annotations

import ast
import hashlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from bihil.paths import PROJECT_ROOT

PACKAGE = "bihil"
FLOWS_DIR = PROJECT_ROOT / "flows"


@dataclass(frozen=True)
class StageCode:
    files: tuple[str, ...]  # source files relative to the project root, in name order
    digests: dict[str, str]  # file -> sha256 of its content

    @property
    def digest(self) -> str:
        h = hashlib.sha256()
        for rel in self.files:
            h.update(rel.encode())
            h.update(bytes.fromhex(self.digests[rel]))
        return h.hexdigest()


class ImportGraph:
    """grimp's graph of the `bihil` package, built once (a served process builds a new one per pipeline run)."""

    def __init__(self) -> None:
        import grimp

        # No cache_dir: grimp would otherwise keep a cache folder in the working directory.
        self._graph = grimp.build_graph(PACKAGE, cache_dir=None)
        self.modules: frozenset[str] = frozenset(self._graph.modules)

    def imported_by(self, module: str) -> set[str]:
        return set(self._graph.find_modules_directly_imported_by(module))

    def closure(self, modules: set[str], dynamic: Mapping[str, Iterable[str]] | None = None) -> set[str]:
        """`modules`, what they import transitively, and the parent packages that importing them runs;
        `dynamic`: module -> the modules it imports by a name from the config."""
        dynamic = dynamic or {}
        todo, seen = list(modules), set()
        while todo:
            m = todo.pop()
            if m in seen:
                continue
            seen.add(m)
            parts = m.split(".")
            todo += [".".join(parts[:i]) for i in range(1, len(parts))]
            todo += self.imported_by(m)
            todo += dynamic.get(m, ())
        return seen


def module_file(module: str) -> Path:
    """The source file of a `bihil` module (a package's `__init__.py`)."""
    base = PROJECT_ROOT.joinpath(*module.split("."))
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


def flow_imports(path: Path, modules: frozenset[str]) -> tuple[set[str], set[Path]]:
    """The `bihil` modules a flow file imports anywhere in it, and the sibling flow files it imports (flows/ is
    not a package: a flow imports another as a top-level module)."""
    try:
        tree = ast.parse(path.read_text(), filename=str(path))
    except (OSError, SyntaxError) as err:
        raise ValueError(f"{path}: cannot read the stage's flow file to find the code it runs: {err}") from err
    found: set[str] = set()
    flows: set[Path] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # `from bihil import pipeline` imports the module bihil.pipeline; `from bihil.x import f` imports bihil.x
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        else:
            continue
        for name in names:
            if name in modules:
                found.add(name)
            elif "." not in name and (path.parent / f"{name}.py").is_file():
                flows.add(path.parent / f"{name}.py")
    return found, flows


def stage_code(
    flow_file: str | Path, graph: ImportGraph, dynamic: Mapping[str, Iterable[str]] | None = None
) -> StageCode:
    """Every source file a stage whose entry point is `flow_file` (relative to the project root) can run;
    `dynamic`: module -> the `bihil` modules it imports by a name from the config."""
    unknown = sorted(m for names in (dynamic or {}).values() for m in names if m not in graph.modules)
    if unknown:
        raise ValueError(f"{unknown}: not modules of the {PACKAGE} package (a config names them as code to load)")
    todo, seen_flows, modules = [PROJECT_ROOT / flow_file], set(), set()
    while todo:
        path = todo.pop()
        if path in seen_flows:
            continue
        seen_flows.add(path)
        found, flows = flow_imports(path, graph.modules)
        modules |= found
        todo += flows
    files = sorted(
        {str(module_file(m).relative_to(PROJECT_ROOT)) for m in graph.closure(modules, dynamic)}
        | {str(p.relative_to(PROJECT_ROOT)) for p in seen_flows}
    )
    digests = {rel: hashlib.sha256((PROJECT_ROOT / rel).read_bytes()).hexdigest() for rel in files}
    return StageCode(tuple(files), digests)
