"""File I/O: images through OpenImageIO (PNG, EXR, HDR, JPEG, TIFF, ...), sRGB <-> linear colour.

Images are ``(H, W, C)`` float tensors. Photos in 8/16-bit formats are sRGB-encoded on disk and are
decoded to linear on read (``linear=True``); float formats (EXR, HDR) are linear already. On write, a
linear image goes to a low-dynamic-range file (PNG, JPEG) sRGB-encoded and clamped to [0, 1], and to a
float file (EXR, HDR) unchanged.
"""

from __future__ import annotations

import os
from pathlib import Path

import kornia.color
import numpy as np
import OpenImageIO as oiio
import torch

from .checks import ShapeError

__all__ = ["is_float_format", "linear_to_srgb", "read_image", "srgb_to_linear", "write_image"]

_FLOAT_EXTS = {".exr", ".hdr", ".pfm", ".tif", ".tiff"}


def srgb_to_linear(image: torch.Tensor) -> torch.Tensor:
    """sRGB decoding (IEC 61966-2-1) of values in [0, 1], any shape, differentiable."""
    x = image.clamp(0.0, 1.0)
    return torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055).clamp_min(1e-12) ** 2.4)


def linear_to_srgb(image: torch.Tensor) -> torch.Tensor:
    """sRGB encoding of linear values, any shape; uses kornia's curve on ``(*, 3, H, W)`` layouts.

    Inputs are clamped to [0, 1] first (an sRGB image cannot hold more); the gradient of the curve near
    0 is bounded by kornia's linear toe (slope 12.92), so it stays finite.
    """
    x = image.clamp(0.0, 1.0)
    if x.dim() >= 3 and x.shape[-3] == 3:
        return kornia.color.linear_rgb_to_rgb(x)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)


def is_float_format(path: str | os.PathLike) -> bool:
    """Whether the file extension stores linear float data (EXR/HDR/PFM/TIFF written as float)."""
    return Path(path).suffix.lower() in _FLOAT_EXTS


def read_image(path: str | os.PathLike, linear: bool = True,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Read an image with OpenImageIO as ``(H, W, C)``.

    Args:
        path: any format OpenImageIO reads.
        linear: decode integer (sRGB) formats to linear colour. Float formats are returned unchanged.
        dtype: output floating dtype.

    Raises:
        FileNotFoundError: the file does not exist.
        OSError: OpenImageIO cannot read it (its message is included).
    """
    path = str(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"image not found: {path}")
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise OSError(f"OpenImageIO cannot open {path}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        is_float = spec.format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        if pixels is None:
            raise OSError(f"OpenImageIO cannot read pixels of {path}: {inp.geterror()}")
    finally:
        inp.close()
    img = torch.from_numpy(np.ascontiguousarray(pixels, dtype=np.float32).reshape(spec.height, spec.width,
                                                                                  spec.nchannels))
    if linear and not is_float:
        colour = min(3, img.shape[-1])
        img = img.clone()
        img[..., :colour] = srgb_to_linear(img[..., :colour])
    return img.to(dtype)


def write_image(path: str | os.PathLike, image: torch.Tensor, linear: bool = True) -> Path:
    """Write ``(H, W, C)`` or ``(H, W)`` with OpenImageIO; the format follows the extension.

    Args:
        path: destination; parent folders are created. Written to a temporary name then renamed, so
            a crash never leaves a half-written image.
        image: pixel values; ``linear=True`` means linear colour (sRGB-encoded for 8-bit formats).
        linear: whether ``image`` is linear. Float formats are always written as given.

    Returns:
        The path written.
    """
    path = Path(path)
    img = image.detach().to("cpu", torch.float32)
    if img.dim() == 2:
        img = img[..., None]
    if img.dim() != 3 or img.shape[-1] not in (1, 2, 3, 4):
        raise ShapeError(f"image: expected shape (H, W, C) with C in 1..4, got {tuple(image.shape)}")
    if not bool(torch.isfinite(img).all()):
        raise ValueError(f"image: expected finite values when writing {path}")
    float_out = is_float_format(path)
    if not float_out:
        if linear:
            colour = min(3, img.shape[-1])
            img = img.clone()
            img[..., :colour] = linear_to_srgb(img[..., :colour])
        img = img.clamp(0.0, 1.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    h, w, c = img.shape
    fmt = oiio.HALF if path.suffix.lower() == ".exr" else (oiio.FLOAT if float_out else oiio.UINT8)
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        raise OSError(f"OpenImageIO cannot write {path}: {oiio.geterror()}")
    try:
        if not out.open(str(tmp), oiio.ImageSpec(w, h, c, fmt)):
            raise OSError(f"OpenImageIO cannot open {path} for writing: {out.geterror()}")
        if not out.write_image(img.numpy()):
            raise OSError(f"OpenImageIO failed writing {path}: {out.geterror()}")
    finally:
        out.close()
    os.replace(tmp, path)
    return path
