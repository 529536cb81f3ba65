"""De-lit albedo study: how much shadow local / MoMo-PRT / full-PRT de-lighting leaves in the albedo.

    python scripts/albedo.py [momo_prt.checkpoint=...] [num_targets=3] [modes=[oracle,fit]] [key=value ...]

Artefacts go to the Hydra run dir (``outputs/albedo/<time>/``), see ``configs/albedo.yaml``.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.config_store import register_configs
from momoprt_torch.experiments.albedo import run_albedo_study
from momoprt_torch.fitting import Schedule
from momoprt_torch.timing import torch_threads


def run(cfg: DictConfig) -> dict:
    """The script's work on a composed config (tests call this with Hydra's compose API)."""
    model = hydra.utils.instantiate(cfg.model)
    with torch_threads(cfg.threads):
        return run_albedo_study(
            model, cfg.paths.output_dir, cfg.paths.cache_dir, num_targets=int(cfg.num_targets),
            seed=int(cfg.seed),
            sigma=float(cfg.sigma), width=int(cfg.width), light=str(cfg.light),
            amplitude=float(cfg.amplitude),
            target_rays=int(cfg.target_rays), shadings=list(cfg.shadings), modes=list(cfg.modes),
            momo_prt=OmegaConf.to_container(cfg.momo_prt, resolve=True),
            fit_options={"schedule": Schedule.from_dict(OmegaConf.to_container(cfg.fit, resolve=True)),
                         "loss": hydra.utils.instantiate(cfg.loss),
                         **OmegaConf.to_container(cfg.fitter, resolve=True)},
            albedo=OmegaConf.to_container(cfg.albedo, resolve=True), regions=list(cfg.regions),
            progress=bool(cfg.progress), figure=cfg.figure)


register_configs()  # the typed settings its config composes (the fitter group, ...)


@hydra.main(config_path="../configs", config_name="albedo", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    return run(cfg)


if __name__ == "__main__":
    main()
