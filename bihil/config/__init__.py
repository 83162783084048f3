"""Config composition: Hydra over the structured schema in `schema.py` and the YAML tree in `conf/`.

Compose once per flow (Hydra's compose is not thread-safe) and hand tasks plain dicts."""

from __future__ import annotations

from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, OmegaConf

from bihil.config.counts import check_counts
from bihil.config.schema import Config
from bihil.paths import CONF_DIR

_registered = False


def register_configs() -> None:
    """Register the schema under the name `conf/config.yaml` lists first in its defaults."""
    global _registered
    if not _registered:
        ConfigStore.instance().store(name="base_config", node=Config)
        _registered = True


def compose_config(overrides: list[str] | None = None) -> DictConfig:
    """The project config with Hydra overrides (`["task=balls", "profile=test"]`), validated."""
    register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides or []))
    check_counts(to_dict(cfg))  # ranges the types cannot say (n_episodes=-1): refused here, by key
    return cfg


def to_dict(cfg: DictConfig | dict[str, Any]) -> dict[str, Any]:
    """A plain, resolved dict (what Prefect tasks take)."""
    if isinstance(cfg, dict):
        return cfg
    return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)  # type: ignore[return-value]
