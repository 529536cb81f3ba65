"""Render a model sample in each shading mode (local, MoMo-PRT, full PRT) and compare them (Fig. 2).

    python scripts/render.py [model=ict] [light=ambient] [momo_prt.checkpoint=...] [render=hd]

Artefacts go to the Hydra run dir (``outputs/render/<time>/``): ``<mode>.png/.exr``,
``side_by_side.png``, ``comparison.png`` (with the difference heat map), ``metrics.json``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from momoprt_torch.rendering.compare import render_shading_comparison

log = logging.getLogger(__name__)


def _coefficients(cfg: DictConfig, model) -> dict[str, torch.Tensor]:
    sample = model.sample(torch.Generator().manual_seed(int(cfg.seed)), batch=1, sigma=float(cfg.sigma))
    out = {}
    for name in ("shape", "expression", "color"):
        given = cfg.coefficients.get(name)
        c = sample[name].clone()
        if given is not None:
            vals = torch.as_tensor(list(given), dtype=c.dtype)
            if vals.numel() > c.shape[1]:
                raise ValueError(f"coefficients.{name}: the model has only {c.shape[1]} components, got "
                                 f"{vals.numel()}")
            c.zero_()
            c[0, : vals.numel()] = vals
        out[name] = c
    return out


@hydra.main(config_path="../configs", config_name="render", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    model = instantiate(cfg.model)
    light = instantiate(cfg.light).to(model.dtype)
    r = cfg.render
    metrics = render_shading_comparison(
        model,
        light,
        cfg.paths.output_dir,
        coefficients=_coefficients(cfg, model),
        pose=OmegaConf.to_container(cfg.pose),
        camera=OmegaConf.to_container(cfg.camera),
        width=int(r.width),
        height=None if r.height is None else int(r.height),
        modes=list(cfg.modes),
        momo_prt_checkpoint=cfg.momo_prt.checkpoint,
        full_prt=OmegaConf.to_container(cfg.full_prt),
        per_pixel=bool(r.per_pixel),
        antialias=bool(r.antialias),
        cull_backfaces=bool(r.cull_backfaces),
        background=list(r.background),
    )
    path = Path(cfg.paths.output_dir) / "metrics.json"
    path.write_text(json.dumps(metrics, indent=2))
    log.info("rendered %s (skipped: %s); wrote %s", metrics["rendered"], metrics["skipped"] or "none",
             path.parent)
    return metrics


if __name__ == "__main__":
    main()
