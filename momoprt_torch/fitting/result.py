"""What a fit returns: :class:`FitStep` (one evaluation of the objective), :class:`FitResult` (the
fitted parameters, final rendering, per-iteration history and timings) and :class:`FitError`."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from ..rendering import Camera

__all__ = ["FitError", "FitResult", "FitStep", "record_step"]


class FitError(RuntimeError):
    """A fit ended in a state that must not be written as a result: non-finite parameters, or no face
    pixel left in the image (the face left the view)."""


@dataclass
class FitStep:
    """One evaluation of the fitting objective (:meth:`Fitter.forward`).

    Attributes:
        total: scalar loss (with graph).
        terms: detached, unweighted terms of :class:`FitLoss` (plus ``"total"``).
        image: ``(B, H, W, 3)`` rendering or ``None`` when the image term was off.
        mask: ``(B, H, W)`` bool coverage or ``None``.
        image_weight: ``(B, H, W)`` weight of each pixel in the image loss (coverage x face region).
        light: ``(B, K, 3)`` light used.
        landmarks: ``(B, 68, 2)`` projected model landmarks (pixels).
        landmarks_valid: ``(B, 68)`` bool, landmarks that exist on the model and lie in front of the camera.
    """

    total: torch.Tensor
    terms: dict[str, torch.Tensor]
    image: torch.Tensor | None
    mask: torch.Tensor | None
    image_weight: torch.Tensor | None
    light: torch.Tensor | None
    landmarks: torch.Tensor
    landmarks_valid: torch.Tensor


def _as_list(x: torch.Tensor) -> list:
    return x.detach().cpu().double().tolist()


@dataclass
class FitResult:
    """What :func:`fit` returns (tensors detached, on the fitter's device).

    Attributes:
        shape, expression, color: ``(B, Ks)``, ``(B, Ke)``, ``(B, Kc)`` model coefficients (full model
            length; components that were not fitted are zero).
        axis_angle, translation: ``(B, 3)`` model-to-world pose (radians, mm) composed into the camera.
        light: ``(B, K, 3)`` SH light in model space.
        focal: ``(B, 2)`` focal lengths (pixels) of the final camera.
        camera: the final camera, mapping model space straight to the camera (pose included).
        vertices: ``(B, V, 3)`` fitted shape in model space (mm); albedo ``(B, V, 3)`` linear RGB.
        image: ``(B, H, W, 3)`` final rendering (linear); mask ``(B, H, W)`` bool coverage;
        image_weight: ``(B, H, W)`` pixel weights of the image loss (coverage x face region).
        landmarks: ``(B, 68, 2)`` projected model landmarks (pixels).
        history: per-iteration values: every loss term that was evaluated (NaN where a stage did not
            evaluate it), ``"total"``, ``"stage"`` (stage index) and ``"seconds"`` (wall time).
        stages: per stage: name, iterations run, whether it stopped early, seconds.
        timings: ``total_s`` (wall), ``cpu_total_s`` (process CPU time, robust to other jobs),
            ``iterations``, ``mean_iteration_s``, ``median_iteration_s``, ``bake_s`` (full-PRT bakes),
            ``bakes``, ``setup_s``, ``final_render_s``.
        shading, light_mode, optimizer: the settings used.
    """

    shape: torch.Tensor
    expression: torch.Tensor
    color: torch.Tensor
    axis_angle: torch.Tensor
    translation: torch.Tensor
    light: torch.Tensor
    focal: torch.Tensor
    camera: Camera
    vertices: torch.Tensor
    albedo: torch.Tensor
    image: torch.Tensor
    mask: torch.Tensor
    image_weight: torch.Tensor
    landmarks: torch.Tensor
    history: dict[str, list[float]]
    stages: list[dict]
    timings: dict[str, float]
    shading: str = "local"
    light_mode: str = "closed_form"
    optimizer: str = "adam"

    @property
    def final_loss(self) -> dict[str, float]:
        """The last recorded value of every term."""
        out = {}
        for k, v in self.history.items():
            if k in ("stage", "seconds"):
                continue
            vals = [x for x in v if math.isfinite(x)]
            if vals:
                out[k] = vals[-1]
        return out

    def check(self, require_face: bool = True) -> FitResult:
        """Raise :class:`FitError` if a parameter is not finite or (``require_face``) an image of the batch
        has no face pixel (``image_weight > 0.5``); returns ``self``."""
        params = {
            "shape": self.shape,
            "expression": self.expression,
            "color": self.color,
            "axis_angle": self.axis_angle,
            "translation": self.translation,
            "light": self.light,
            "focal": self.focal,
        }
        bad = [k for k, v in params.items() if not bool(torch.isfinite(v).all())]
        if bad:
            raise FitError(f"fit ({self.shading}): the fit ended with non-finite parameters {bad}")
        if require_face:
            pixels = (self.image_weight > 0.5).flatten(1).sum(1)
            empty = torch.nonzero(pixels == 0).flatten().tolist()
            if empty:
                raise FitError(
                    f"fit ({self.shading}): no face pixel left in the fitted image of batch "
                    f"element(s) {empty} "
                    f"(translation {self.translation[empty[0]].tolist()} mm): the face left the view; check "
                    "the landmarks, the initial pose and the camera"
                )
        return self

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable parameters, settings and timings (no images or meshes)."""
        return {
            "shading": self.shading,
            "light_mode": self.light_mode,
            "optimizer": self.optimizer,
            "coefficients": {
                "shape": _as_list(self.shape),
                "expression": _as_list(self.expression),
                "color": _as_list(self.color),
            },
            "pose": {"axis_angle": _as_list(self.axis_angle), "translation": _as_list(self.translation)},
            "light": _as_list(self.light),
            "camera": {
                "focal": _as_list(self.camera.focal),
                "principal": _as_list(self.camera.principal),
                "rotation": _as_list(self.camera.rotation),
                "translation": _as_list(self.camera.translation),
                "width": self.camera.width,
                "height": self.camera.height,
                "orthographic": self.camera.orthographic,
            },
            "final_loss": self.final_loss,
            "stages": self.stages,
            "timings": self.timings,
        }



def record_step(history: dict[str, list[float]], terms: Mapping[str, torch.Tensor], stage: int,
                seconds: float) -> None:
    """Append one iteration's loss ``terms`` to ``history`` (:attr:`FitResult.history`): a term first seen
    now is back-filled with NaN, a term this iteration did not evaluate gets NaN.

    Example:
        >>> h = {"stage": [], "seconds": []}
        >>> record_step(h, {"total": torch.tensor(2.0)}, 0, 0.1)
        >>> record_step(h, {"total": torch.tensor(1.0), "image": torch.tensor(0.5)}, 1, 0.1)
        >>> h["image"], h["stage"]
        ([nan, 0.5], [0, 1])
    """
    n = len(history["stage"])
    for key, val in terms.items():
        history.setdefault(key, [math.nan] * n).append(float(val))
    for key, vals in history.items():
        if key not in terms and key not in ("stage", "seconds"):
            vals.append(math.nan)
    history["stage"].append(stage)
    history["seconds"].append(seconds)
