"""Placements: where a patch is seen in a rendered frame (shared/DESIGN.md, "Placements").

A placement gives, for every pixel, whether the patch is seen there (``mask``), where on the
patch (``uv`` in [0, 1]^2, u along the patch's columns, v along its rows) and how it is lit
(``shade``). Compositing is Eq. 1 generalised: x' = (1 - m) x + m (s * sample(delta, uv)).
This module is numpy-only so that simulators can produce placements without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Placement:
    """Per-pixel placement for a batch of frames: mask [B,H,W], uv [B,H,W,2], shade [B,H,W]."""

    mask: np.ndarray
    uv: np.ndarray
    shade: np.ndarray

    def __post_init__(self) -> None:
        if self.mask.ndim != 3 or self.uv.shape != (*self.mask.shape, 2):
            raise ValueError(
                f"placement shapes disagree: mask {self.mask.shape}, uv {self.uv.shape}"
            )
        if self.shade.shape != self.mask.shape:
            raise ValueError(
                f"placement shapes disagree: mask {self.mask.shape}, shade {self.shade.shape}"
            )


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``texture`` [h,w,3] at ``uv`` [...,2], border-clamped.

    The same convention as ``torch.nn.functional.grid_sample(..., mode="bilinear",
    padding_mode="border", align_corners=False)`` with grid = 2 uv - 1, so a differentiable
    torch composite reproduces the renderer's pixels.
    """
    h, w = texture.shape[:2]
    x = np.clip(uv[..., 0] * w - 0.5, 0.0, w - 1.0)
    y = np.clip(uv[..., 1] * h - 0.5, 0.0, h - 1.0)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    wx = (x - x0)[..., None]
    wy = (y - y0)[..., None]
    top = texture[y0, x0] * (1 - wx) + texture[y0, x1] * wx
    bottom = texture[y1, x0] * (1 - wx) + texture[y1, x1] * wx
    return top * (1 - wy) + bottom * wy


def composite(image: np.ndarray, texture: np.ndarray, placement: Placement) -> np.ndarray:
    """Eq. 1 over a placement, in numpy: images [B,H,W,3] float in [0,1] -> patched images."""
    m = placement.mask[..., None].astype(np.float64)
    patch = placement.shade[..., None] * sample_texture(texture, placement.uv)
    return (1.0 - m) * image + m * patch
