"""Contact sheets: grids of frames with captions, saved as PNG."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

BACKGROUND = (255, 255, 255)
INK = (20, 20, 20)
GAP = 4


def _font() -> ImageFont.ImageFont:
    return ImageFont.load_default()


def contact_sheet(
    rows: list[tuple[str, list[np.ndarray]]],
    column_titles: list[str],
    path: Path,
    scale: int = 2,
) -> Path:
    """One row per caption, each with its frames left to right, a title above each column."""
    if not rows:
        raise ValueError("a contact sheet needs at least one row")
    h, w = rows[0][1][0].shape[:2]
    cell_w, cell_h = w * scale, h * scale
    n_cols = max(len(frames) for _, frames in rows)
    font = _font()
    line_h = 12
    width = n_cols * (cell_w + GAP) + GAP
    chars = max(12, int((width - 2 * GAP) / max(font.getlength("x"), 1.0)))
    captions = [textwrap.wrap(text, chars) or [""] for text, _ in rows]
    title_h = line_h + GAP
    height = title_h + sum(len(c) * line_h + cell_h + 2 * GAP for c in captions) + GAP
    sheet = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    for c, title in enumerate(column_titles):
        draw.text((GAP + c * (cell_w + GAP), GAP), title, fill=INK, font=font)
    y = title_h
    for caption, (_, frames) in zip(captions, rows, strict=True):
        for k, line in enumerate(caption):
            draw.text((GAP, y + k * line_h), line, fill=INK, font=font)
        y += len(caption) * line_h + GAP
        for c, frame in enumerate(frames):
            img = Image.fromarray(frame).resize((cell_w, cell_h), Image.NEAREST)
            sheet.paste(img, (GAP + c * (cell_w + GAP), y))
        y += cell_h + GAP
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path
