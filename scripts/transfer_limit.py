"""Time against error of a compressed and pruned MoMo-PRT regression (issue: the transfer at its limit).

    python scripts/transfer_limit.py momo_prt.checkpoint=outputs/train/<date>/momoprt.safetensors
"""

import logging

import hydra
from omegaconf import DictConfig

from momoprt_torch import TransferRegression
from momoprt_torch.experiments.transfer_limit import run_transfer_limit

log = logging.getLogger("transfer_limit")


@hydra.main(config_path="../configs", config_name="transfer_limit", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    model = hydra.utils.instantiate(cfg.model)
    reg = TransferRegression.load(cfg.momo_prt.checkpoint, model=model)
    settings = hydra.utils.instantiate(cfg.study, _convert_="all")
    metrics = run_transfer_limit(model, reg, cfg.paths.output_dir, settings,
                                 checkpoint=cfg.momo_prt.checkpoint)
    log.info("pick: %s", metrics["pick"])
    return metrics


if __name__ == "__main__":
    main()
