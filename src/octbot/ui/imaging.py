"""B-scans, en-face MIPs and placeholders as display images: contrast re-mapped in dB, resampled to
their true aspect in mm, with scale bars. Pure numpy + Pillow (both release the GIL for the pixel
work); the console calls these in its worker thread, never on the daemon's loop."""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

RGB = NDArray[np.uint8]

PANEL_WIDTH_PX = 480  # the imaging panel's images are drawn this wide (the panel is ≈500 px)
BAR_COLOUR = (255, 214, 0)  # a yellow that stays visible on black tissue and on white cornea


@functools.lru_cache(maxsize=4)
def _font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size_px)


def contrast_lut(source_db: tuple[float, float], display_db: tuple[float, float]) -> NDArray:
    """The 256-entry table that re-maps a uint8 image encoded over `source_db` to `display_db`
    (a narrower window raises the contrast)."""
    s0, s1 = source_db
    d0, d1 = display_db
    db = s0 + np.arange(256) * ((s1 - s0) / 255.0)
    span = max(d1 - d0, 1e-6)
    return np.clip(np.round((db - d0) * (255.0 / span)), 0, 255).astype(np.uint8)


def fit_px(width_mm: float, height_mm: float, width_px: int = PANEL_WIDTH_PX) -> tuple[int, int]:
    """(width, height) in pixels that keep the true aspect of a `width_mm` × `height_mm` field."""
    h = round(width_px * height_mm / width_mm) if width_mm > 0 else width_px
    return width_px, int(min(max(h, 16), 4 * width_px))


def _nice_bar_mm(field_mm: float) -> float:
    """A round scale-bar length near a fifth of the field."""
    target = field_mm / 5
    for v in (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0):
        if v >= target:
            return v
    return 10.0


def _draw_scale_bars(
    draw: ImageDraw.ImageDraw, size_px: tuple[int, int], width_mm: float, height_mm: float
) -> None:
    """An L of two bars in the lower left corner: lateral (horizontal) and depth (vertical), both
    the same length in mm and labelled, so a resampled or non-square image still reads true."""
    w, h = size_px
    bar_mm = _nice_bar_mm(min(width_mm, height_mm))
    bx = max(2, round(bar_mm * w / width_mm))
    by = max(2, round(bar_mm * h / height_mm))
    x0, y0 = 10, h - 10
    thick = 3
    draw.rectangle((x0, y0 - thick, x0 + bx, y0), fill=BAR_COLOUR)
    draw.rectangle((x0, y0 - by, x0 + thick, y0), fill=BAR_COLOUR)
    draw.text((x0 + bx + 6, y0 - 13), f"{bar_mm:g} mm", fill=BAR_COLOUR, font=_font(13))


def _caption(draw: ImageDraw.ImageDraw, text: str) -> None:
    box = draw.textbbox((8, 6), text, font=_font(13))
    draw.rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=(0, 0, 0))
    draw.text((8, 6), text, fill=(235, 235, 235), font=_font(13))


@functools.lru_cache(maxsize=32)
def _overlay(
    size_px: tuple[int, int], width_mm: float, height_mm: float, caption: str
) -> Image.Image:
    """Scale bars and caption on a transparent layer, drawn once per geometry and caption."""
    img = Image.new("RGBA", size_px, (0, 0, 0, 0))
    draw = ImageDraw.Draw(img)
    _draw_scale_bars(draw, size_px, width_mm, height_mm)
    _caption(draw, caption)
    return img


def render_gray(
    image_u8: NDArray[np.uint8],
    width_mm: float,
    height_mm: float,
    source_db: tuple[float, float],
    display_db: tuple[float, float],
    caption: str,
    width_px: int = PANEL_WIDTH_PX,
) -> RGB:
    """A grey-scale OCT image (rows = depth or slow axis, columns = lateral) as a display RGB of
    true aspect, re-mapped from `source_db` to `display_db`, with scale bars and a caption.

    Every step is one Pillow call on the whole image (C, GIL released): resample first (a box
    filter averages speckle rather than aliasing it), then re-map the few pixels left."""
    size = fit_px(width_mm, height_mm, width_px)
    img = Image.fromarray(np.ascontiguousarray(image_u8)).resize(size, Image.BOX)
    img = img.point(contrast_lut(source_db, display_db).tolist()).convert("RGB")
    overlay = _overlay(size, float(width_mm), float(height_mm), caption)
    img.paste(overlay, (0, 0), overlay)
    return np.asarray(img)


def placeholder(
    text: str, width_mm: float, height_mm: float, width_px: int = PANEL_WIDTH_PX
) -> RGB:
    """A dark frame of the image's size with `text` in the middle (no image has arrived yet)."""
    w, h = fit_px(width_mm, height_mm, width_px)
    img = Image.new("RGB", (w, h), (38, 38, 44))
    draw = ImageDraw.Draw(img)
    font = _font(20)
    box = draw.textbbox((0, 0), text, font=font)
    tw, th = box[2] - box[0], box[3] - box[1]
    draw.text(((w - tw) / 2, (h - th) / 2), text, fill=(200, 200, 200), font=font)
    draw.rectangle((0, 0, w - 1, h - 1), outline=(90, 90, 100))
    return np.asarray(img)
