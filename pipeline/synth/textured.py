"""Scans as a studio hands them over: a textured OBJ (+ MTL + PNG) and the turntable the subject stands on.

The texture reproduces the vertex colours at every face corner: each triangle has its own 4 x 4 texel cell, one
2 x 2 block a corner, so a bilinear sample at the block's first texel centre sees that corner's colour only
(pipeline/formats/textures.py samples it back at the vertices). Used by ``posable synth --export studio`` and by
tests/test_textured_scans.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CELL = 4
"""Texels a side of each triangle's cell in the atlas."""
TURNTABLE_RADIUS_M = 0.5
TURNTABLE_THICKNESS_M = 0.02
TURNTABLE_GAP_M = 0.10
"""The turntable's top lies this far below the scan's lowest sample (the scanner sees the upper body only)."""
TURNTABLE_SEGMENTS = 48
TURNTABLE_GREY = (128, 128, 128)
"""Far from every marker colour (pipeline/synth/markerplan.py), so ingest may drop it."""


def atlas(faces: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(image (H, W, 3) uint8, corner_uv (F, 3, 2))``: triangle f's corner k has colour ``colours[faces[f, k]]``
    at its UV (OBJ convention: v up from the bottom row)."""
    n = len(faces)
    cols = max(int(np.ceil(np.sqrt(n))), 1)
    rows = max(int(np.ceil(n / cols)), 1)
    h, w = rows * CELL, cols * CELL
    image = np.zeros((h, w, 3), np.uint8)
    f = np.arange(n)
    x0, y0 = (f % cols) * CELL, (f // cols) * CELL
    offsets = ((0, 0), (2, 0), (0, 2))  # corner k's 2 x 2 block in the cell
    uv = np.zeros((n, 3, 2))
    for k, (dx, dy) in enumerate(offsets):
        for ex in (0, 1):
            for ey in (0, 1):
                image[y0 + dy + ey, x0 + dx + ex] = colours[faces[:, k]]
        uv[:, k, 0] = (x0 + dx + 0.5) / w
        uv[:, k, 1] = 1.0 - (y0 + dy + 0.5) / h
    return image, uv


def write_textured_obj(path: Path, points: np.ndarray, faces: np.ndarray, colours: np.ndarray, materials: int = 1,
                       comments: tuple[str, ...] = ()) -> None:
    """``path`` (.obj) with ``<stem>.mtl`` and one PNG ``<stem>_<m>.png`` per material (the same atlas); the faces
    split among the materials in turn. ``comments``: ``#`` lines at the top."""
    from pipeline.formats.images import write_png

    path = Path(path)
    image, uv = atlas(faces, colours)
    stem = path.stem
    mtl = []
    for m in range(materials):
        write_png(path.parent / f"{stem}_{m}.png", image)
        mtl.append(f"newmtl skin{m}\nKd 1 1 1\nmap_Kd -s 1 1 1 {stem}_{m}.png\n")
    (path.parent / f"{stem}.mtl").write_text("".join(mtl))
    lines = [f"# {c}" for c in comments] + [f"mtllib {stem}.mtl"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in points]
    lines += [f"vt {u:.9g} {v:.9g}" for u, v in uv.reshape(-1, 2)]
    part = np.arange(len(faces)) % materials
    for m in range(materials):
        lines.append(f"usemtl skin{m}")
        for i in np.flatnonzero(part == m):
            a, b, c = faces[i] + 1
            t = 3 * i + 1
            lines.append(f"f {a}/{t} {b}/{t + 1} {c}/{t + 2}")
    path.write_text("\n".join(lines) + "\n")


def turntable(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A grey disc under a scan, in posable's frame (metres, Y up): ``(points (P, 3), faces (T, 3), colours (P, 3))``
    with faces indexing its own points. Centred under the scan's samples ``points``, its top
    :data:`TURNTABLE_GAP_M` below the lowest; :data:`TURNTABLE_RADIUS_M` across, :data:`TURNTABLE_THICKNESS_M`
    thick, closed (top and bottom fans, the rim), a piece apart from the body."""
    n = TURNTABLE_SEGMENTS
    centre = np.array([points[:, 0].mean(), points[:, 1].min() - TURNTABLE_GAP_M, points[:, 2].mean()])
    angle = 2 * np.pi * np.arange(n) / n
    ring = np.c_[TURNTABLE_RADIUS_M * np.sin(angle), np.zeros(n), TURNTABLE_RADIUS_M * np.cos(angle)]
    down = np.array([0.0, -TURNTABLE_THICKNESS_M, 0.0])
    out = np.vstack([ring, ring + down, [[0.0, 0.0, 0.0]], [down]]) + centre  # top ring, bottom ring, centres
    i, j = np.arange(n), (np.arange(n) + 1) % n
    top, bottom = 2 * n, 2 * n + 1
    faces = np.concatenate([
        np.c_[np.full(n, top), i, j],            # top, facing up
        np.c_[np.full(n, bottom), n + j, n + i],  # bottom, facing down
        np.c_[i, n + i, n + j], np.c_[i, n + j, j],  # the rim, facing out
    ]).astype(np.int64)
    return out, faces, np.tile(np.array(TURNTABLE_GREY, np.uint8), (len(out), 1))
