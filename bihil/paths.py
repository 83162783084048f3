"""Where the code is and where the outputs go.

- `PROJECT_ROOT`: the checkout that holds this `bihil` package: its `flows/` and the sources the stage
  fingerprints digest. Code, never outputs: two checkouts that share one venv import one package.
- `CONF_DIR`: the config tree the flows compose from: the package's checkout's `conf/` (it matches the
  structured configs the code checks it against), else `conf/` in the directory the command runs from.
- `resolve(path)`: a config path (`paths.*`, the MLflow database, the Prefect home) as given when absolute,
  else under the directory the command is run from (`run_root()`), as any command line tool reads a
  relative path. Worker processes inherit that directory."""

from __future__ import annotations

from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]
CONF_NAME = "conf"
CONF_ROOT_FILE = "config.yaml"  # what a config tree holds (conf/config.yaml)


class ConfigDirError(FileNotFoundError):
    pass


def run_root() -> Path:
    """The directory the command is run from: relative output paths are under it."""
    return Path.cwd()


def resolve(path: str | Path) -> Path:
    """A config path: absolute as given, relative to the directory the command is run from otherwise."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else run_root() / p


def find_conf_dir(package_root: Path = PROJECT_ROOT, cwd: Path | None = None) -> Path:
    """The package's checkout's conf/, else ./conf (a package installed without its checkout)."""
    candidates = [package_root / CONF_NAME, (cwd or Path.cwd()) / CONF_NAME]
    for c in candidates:
        if (c / CONF_ROOT_FILE).is_file():
            return c.resolve()
    raise ConfigDirError(
        f"no config tree: neither {' nor '.join(str(c / CONF_ROOT_FILE) for c in candidates)} exists; run from "
        "the bihil checkout, or install bihil from it (pip install -e <checkout>)"
    )


def __getattr__(name: str) -> Path:
    # CONF_DIR is looked up when used, so importing bihil.paths never fails (the error names the places).
    if name == "CONF_DIR":
        return find_conf_dir()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
