"""8-bit pictures: PNG writing through OpenImageIO, and contact sheets of several pictures.

Images are numpy arrays, ``(H, W, 3)`` (or ``(H, W)``, ``(H, W, 1)``, ``(H, W, 4)``) uint8 sRGB,
row 0 at the top, as :mod:`pipeline.pictures.render` makes them. PNGs are written atomically through
:func:`pipeline.asset.atomic_path`; OpenImageIO stamps no time into them, so the same image
gives the same bytes.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import OpenImageIO as oiio
from numpy.typing import ArrayLike, NDArray

from pipeline.asset import atomic_path

_LABEL_FONT = "DroidSans"  # embedded in OpenImageIO, so labels need no system fonts
_LABEL_PX = 16


def _as_image(image: ArrayLike) -> NDArray[np.uint8]:
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] not in (1, 3, 4) or 0 in a.shape[:2]:
        raise ValueError(f"image must be (H, W[, 1|3|4]) uint8, got {np.shape(image)} {a.dtype}")
    return np.ascontiguousarray(a)


SOFTWARE = "posable"
"""The PNG ``Software`` text every picture posable writes carries (:func:`is_posable_png`)."""


def is_posable_png(path: str | os.PathLike[str]) -> bool:
    """True for a PNG that :func:`write_png` wrote (its ``Software`` text is :data:`SOFTWARE`)."""
    image = oiio.ImageInput.open(str(path))
    if image is None:
        oiio.geterror()
        return False
    try:
        return image.format_name() == "png" and image.spec().getattribute("Software") == SOFTWARE
    finally:
        image.close()


def write_png(path: str | os.PathLike[str], image: ArrayLike) -> None:
    """Write an 8-bit image to ``path`` as PNG, atomically. Raises OSError if OIIO cannot."""
    a = _as_image(image)
    height, width, channels = a.shape
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise OSError(f"{path}: cannot create a PNG writer: {oiio.geterror()}")
        spec = oiio.ImageSpec(width, height, channels, oiio.UINT8)
        spec.attribute("Software", SOFTWARE)
        ok = out.open(str(tmp), spec)
        ok = ok and out.write_image(a)
        error = out.geterror()
        out.close()
        if not ok:
            raise OSError(f"{path}: cannot write PNG: {error}")


def contact_sheet(
    images: Sequence[ArrayLike],
    columns: int,
    labels: Sequence[str] | None = None,
    gap: int = 8,
    background: tuple[int, int, int] = (255, 255, 255),
) -> NDArray[np.uint8]:
    """Tile RGB images into one ``(H, W, 3)`` uint8 sheet, row by row, ``columns`` per row.

    Every cell is as large as the largest image; smaller images sit top-left in theirs. With
    ``labels`` (one per image), each cell gets its label in dark grey under the picture.
    ``gap`` is the spacing in pixels around and between cells.
    """
    tiles = [_as_image(i) for i in images]
    if not tiles:
        raise ValueError("contact_sheet needs at least one image")
    if any(t.shape[2] != 3 for t in tiles):
        raise ValueError("contact_sheet takes RGB images (H, W, 3)")
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    if labels is not None and len(labels) != len(tiles):
        raise ValueError(f"need one label per image: {len(labels)} labels for {len(tiles)} images")
    cell_h = max(t.shape[0] for t in tiles) + (_LABEL_PX + 6 if labels is not None else 0)
    cell_w = max(t.shape[1] for t in tiles)
    rows = -(-len(tiles) // columns)
    sheet = np.empty((gap + rows * (cell_h + gap), gap + columns * (cell_w + gap), 3), dtype=np.uint8)
    sheet[:] = np.asarray(background, dtype=np.uint8)
    origins = []
    for k, tile in enumerate(tiles):
        top = gap + (k // columns) * (cell_h + gap)
        left = gap + (k % columns) * (cell_w + gap)
        sheet[top : top + tile.shape[0], left : left + tile.shape[1]] = tile
        origins.append((top + tile.shape[0], left))
    if labels is None:
        return sheet
    buf = oiio.ImageBuf(oiio.ImageSpec(sheet.shape[1], sheet.shape[0], 3, oiio.UINT8))
    buf.set_pixels(oiio.ROI(0, sheet.shape[1], 0, sheet.shape[0], 0, 1, 0, 3), sheet)
    for (bottom, left), text in zip(origins, labels, strict=True):
        if text:
            oiio.ImageBufAlgo.render_text(
                buf, left + 2, bottom + _LABEL_PX + 1, str(text), _LABEL_PX, _LABEL_FONT, [0.2, 0.2, 0.2]
            )
    return np.asarray(buf.get_pixels(oiio.UINT8), dtype=np.uint8).reshape(sheet.shape)
