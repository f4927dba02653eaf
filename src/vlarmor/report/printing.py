"""Printable patches: the patch at an exact physical size, with a scale bar, as PNG or PDF.

Printed at 100% (no "fit to page"), the patch measures ``size_cm`` on paper: the file carries
its resolution, and the scale bar beside the patch lets anyone check the print with a ruler.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from vlarmor.errors import VlarmorError

CM_PER_INCH = 2.54


def cm_to_px(cm: float, dpi: int) -> int:
    return round(cm / CM_PER_INCH * dpi)


def printable(texture: np.ndarray, size_cm: float, dpi: int = 300) -> Image.Image:
    """The page: the patch ``size_cm`` wide, a margin, and a scale bar in whole centimetres."""
    arr = np.asarray(texture)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise VlarmorError(f"patch image must be HxWx3, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        if not np.isfinite(arr).all() or arr.min() < 0 or arr.max() > 1:
            raise VlarmorError("patch values must be finite and in [0, 1]")
        arr = np.round(arr * 255).astype(np.uint8)
    if not 0.5 <= size_cm <= 200:
        raise VlarmorError(f"print size must be 0.5..200 cm, got {size_cm}")
    if not 72 <= dpi <= 1200:
        raise VlarmorError(f"dpi must be 72..1200, got {dpi}")
    side = cm_to_px(size_cm, dpi)
    # nearest neighbour keeps every optimised texel a uniform square of ink
    patch = Image.fromarray(arr).resize((side, side), Image.NEAREST)
    margin = cm_to_px(1.0, dpi)
    bar_cm = max(1, min(5, int(size_cm)))
    bar_h = cm_to_px(0.3, dpi)
    text_h = cm_to_px(0.6, dpi)
    page = Image.new("RGB", (side + 2 * margin, side + 2 * margin + bar_h + 2 * text_h), "white")
    page.paste(patch, (margin, margin))
    draw = ImageDraw.Draw(page)
    y = margin + side + text_h // 2
    font = ImageFont.load_default(size=max(10, text_h // 2))
    for k in range(bar_cm):  # alternating black and white centimetres
        x0 = margin + cm_to_px(k, dpi)
        x1 = margin + cm_to_px(k + 1, dpi)
        draw.rectangle([x0, y, x1, y + bar_h], fill="black" if k % 2 == 0 else "white",
                       outline="black")
    draw.text((margin, y + bar_h + text_h // 4),
              f"{bar_cm} cm  |  patch {size_cm:g} x {size_cm:g} cm at {dpi} dpi; print at 100%",
              fill="black", font=font)
    return page


def export_patch(texture: np.ndarray, size_cm: float, out: Path, dpi: int = 300) -> Path:
    out = Path(out)
    if out.suffix.lower() not in (".png", ".pdf"):
        raise VlarmorError(f"export to .png or .pdf, got {out.name}")
    page = printable(texture, size_cm, dpi)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".pdf":
        page.save(out, "PDF", resolution=float(dpi))
    else:
        page.save(out, dpi=(dpi, dpi))
    return out
