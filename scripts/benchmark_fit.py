"""The real fitting step and the whole fit, timed as ``fit`` runs them (issue #16).

    python scripts/benchmark_fit.py                                  # ICT-FaceKit, 256 x 256
    python scripts/benchmark_fit.py momo_prt.checkpoint=outputs/train/<date_time>/momoprt.safetensors
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.config_store import register_configs
from momoprt_torch.experiments.benchmark_fit import benchmark_fit_step, stand_in_regression
from momoprt_torch.transfer import TransferRegression

register_configs()  # the typed settings its config composes (the fitter group, ...)


@hydra.main(config_path="../configs", config_name="benchmark_fit", version_base="1.3")
def main(cfg: DictConfig) -> float:
    model = hydra.utils.instantiate(cfg.model)
    if cfg.momo_prt.checkpoint:
        reg = TransferRegression.load(cfg.momo_prt.checkpoint, model=model)
    else:
        reg = stand_in_regression(model, cfg.stand_in.params, num_rays=int(cfg.stand_in.num_rays))
    m = benchmark_fit_step(
        model,
        reg,
        HydraConfig.get().runtime.output_dir,
        width=int(cfg.width),
        iterations=int(cfg.iterations),
        warmup=int(cfg.warmup),
        shadings=list(cfg.shadings),
        fitter=OmegaConf.to_container(cfg.fitter),
        whole_fit=bool(cfg.whole_fit),
        threads=cfg.threads,
        seed=int(cfg.seed),
        schedule=OmegaConf.to_container(cfg.fit),
        mask=cfg.target.mask,
        batch=int(cfg.batch),
    )
    return float(m.get("iteration_ms/momo_prt", m.get("iteration_ms/local")))


if __name__ == "__main__":
    main()
