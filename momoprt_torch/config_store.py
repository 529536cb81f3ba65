"""Typed settings in Hydra's ConfigStore, so that a default lives in one place: the library's dataclass.

:func:`register_configs` stores each dataclass below as a config group option that the YAML configs
compose through their defaults lists (``- fitter: default``), instead of repeating its
values; a value set in a YAML file or on the command line is then checked against the field's type. Every
script calls it before Hydra composes (and ``tests/conftest.py`` before the tests compose).

=============================  ==============================================================
group                          dataclass
=============================  ==============================================================
``fitter``                     :class:`momoprt_torch.fitting.FitterOptions` (with its
                               ``illumination`` and ``full_prt`` options)
``pareto/<section>``           each section of :class:`momoprt_torch.experiments.pareto.ParetoSettings`
                               (``baseline``, ``training``, ...; ``- pareto/baseline@baseline: default``)
``table1/full_prt``            :class:`momoprt_torch.experiments.table1.FullPRTSettings`
``table1/ray_selection``       :class:`momoprt_torch.experiments.table1.RaySelectionSettings`
``table1/momo_prt``            :class:`momoprt_torch.experiments.table1.MomoPRTSettings`
``mitsuba_compare/mitsuba``    :class:`momoprt_torch.experiments.mitsuba_compare.MitsubaSettings`
``mitsuba_compare/full_prt``   :class:`momoprt_torch.experiments.mitsuba_compare.FullPRTSweepSettings`
``mitsuba_compare/timing``     :class:`momoprt_torch.experiments.mitsuba_compare.FrameTimingSettings`
``momo_prt/source``            :class:`momoprt_torch.experiments.training.TransferSource` (a checkpoint or
                               in-process training; ``- momo_prt/source@momo_prt: default``, its bakes
                               from the ``bake/`` group: ``- bake@momo_prt.train.bake: quick``)
=============================  ==============================================================

and the schedule presets as options of the ``fit`` group (:data:`PRESETS`): ``fit=default``
(:meth:`~momoprt_torch.fitting.Schedule.default`) and ``fit=fast``
(:meth:`~momoprt_torch.fitting.Schedule.fast`); a YAML schedule in ``configs/fit/`` extends one
(``defaults: [default, _self_]``).

Experiment schemas are named by import path, like a ``_target_``, so that the library imports no
experiment code (they load when registered).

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

from collections.abc import Mapping

from hydra.core.config_store import ConfigStore
from hydra.utils import get_object

from .fitting.options import FitterOptions
from .fitting.schedule import Schedule

__all__ = ["PRESETS", "SCHEMAS", "register_configs", "schemas"]

#: ``(group, dataclass or its import path)`` stored as option ``default`` of each group; a path to a
#: ``{section: dataclass}`` mapping stores one group ``<group>/<section>`` per entry
SCHEMAS = (("fitter", FitterOptions),
           ("pareto", "momoprt_torch.experiments.pareto.SECTIONS"),
           ("table1/full_prt", "momoprt_torch.experiments.table1.FullPRTSettings"),
           ("table1/ray_selection", "momoprt_torch.experiments.table1.RaySelectionSettings"),
           ("table1/momo_prt", "momoprt_torch.experiments.table1.MomoPRTSettings"),
           ("mitsuba_compare/mitsuba", "momoprt_torch.experiments.mitsuba_compare.MitsubaSettings"),
           ("mitsuba_compare/full_prt", "momoprt_torch.experiments.mitsuba_compare.FullPRTSweepSettings"),
           ("mitsuba_compare/timing", "momoprt_torch.experiments.mitsuba_compare.FrameTimingSettings"),
           ("momo_prt/source", "momoprt_torch.experiments.training.TransferSource"))


#: ``(group, option, factory)``: config group options whose values are the dataclass instance the factory
#: returns (the library's presets, so that no YAML file repeats them)
PRESETS = (("fit", "default", Schedule.default), ("fit", "fast", Schedule.fast))


def schemas() -> list[tuple[str, type]]:
    """:data:`SCHEMAS` resolved: every ``(group, dataclass)`` pair (this imports the experiment modules)."""
    out = []
    for group, node in SCHEMAS:
        node = get_object(node) if isinstance(node, str) else node
        if isinstance(node, Mapping):
            out += [(f"{group}/{section}", cls) for section, cls in node.items()]
        else:
            out.append((group, node))
    return out


def register_configs() -> None:
    """Store :func:`schemas` and :data:`PRESETS` in Hydra's ConfigStore (idempotent)."""
    store = ConfigStore.instance()
    for group, node in schemas():
        store.store(group=group, name="default", node=node)
    for group, name, factory in PRESETS:
        store.store(group=group, name=name, node=factory())
