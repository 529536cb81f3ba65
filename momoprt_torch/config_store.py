"""Typed settings in Hydra's ConfigStore, so that a default lives in one place: the library's dataclass.

:func:`register_configs` stores each dataclass below as a config group option that the YAML configs
compose through their defaults lists (``- fitter/illumination: default``), instead of repeating its
values; a value set in a YAML file or on the command line is then checked against the field's type. Every
script calls it before Hydra composes (and ``tests/conftest.py`` before the tests compose).

=============================  ======================================================
group (package)                dataclass
=============================  ======================================================
``fitter/illumination``        :class:`momoprt_torch.fitting.IlluminationOptions`
``fitter/full_prt``            :class:`momoprt_torch.fitting.FullPRTOptions`
=============================  ======================================================

Example:
    >>> from pathlib import Path
    >>> from hydra import compose, initialize_config_dir
    >>> register_configs()
    >>> configs = Path(__file__).resolve().parents[1] / "configs"
    >>> with initialize_config_dir(config_dir=str(configs), version_base="1.3"):
    ...     cfg = compose("fit", overrides=["fitter.illumination.max_pixels=4096"])
    >>> cfg.fitter.illumination.max_pixels, cfg.fitter.full_prt.rebake_every
    (4096, 10)
"""

from __future__ import annotations

from hydra.core.config_store import ConfigStore

from .fitting.options import FullPRTOptions, IlluminationOptions

__all__ = ["SCHEMAS", "register_configs"]

#: ``(group, dataclass)`` stored as option ``default`` of each group
SCHEMAS = (("fitter/illumination", IlluminationOptions), ("fitter/full_prt", FullPRTOptions))


def register_configs() -> None:
    """Store :data:`SCHEMAS` in Hydra's ConfigStore (idempotent)."""
    store = ConfigStore.instance()
    for group, node in SCHEMAS:
        store.store(group=group, name="default", node=node)
