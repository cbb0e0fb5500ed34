"""``posable render ASSET --take NAME``: a contact sheet of a baked take, read back through its shot layer.

The frames are read with usd-core from ``anim/<take>/shot.usda`` (the value clips over the composed asset), so
the picture shows what a DCC or renderer gets: the render mesh ``/Body/Rig/surface`` at each chosen frame, every
panel from the same camera (framing all of them), labelled with its frame number and time. Rendering is
:mod:`pipeline.pictures.render`'s CPU ray casting.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError

PANEL = (400, 250)
"""Pixels of one panel (width, height)."""
VIEW = (0.55, 0.3, 1.0)
"""Direction from the body towards the camera: front left, slightly from above (the reaching arm is the left)."""


def shot_path(asset_dir: Path, take: str) -> Path:
    from pipeline.asset import AssetLayout

    return AssetLayout(Path(asset_dir).resolve()).anim_dir(take) / "shot.usda"


def pick_frames(start: int, end: int, count: int) -> list[int]:
    """``count`` frames spread evenly over ``start..end`` (both included), without repeats."""
    if count < 1:
        raise InputError("--count", f"expected at least 1 frame, got {count}")
    return sorted({round(float(f)) for f in np.linspace(start, end, min(count, end - start + 1))})


def read_take_frames(shot: Path, frames: list[int] | None = None, count: int = 8
                     ) -> tuple[list[int], list[NDArray[np.float64]], NDArray[np.int64], float]:
    """``(frames, points per frame (N, 3), triangles (T, 3), frames per second)`` of the render mesh in ``shot``."""
    from pipeline.usd.schemas import register_schemas

    register_schemas()
    from pxr import Usd, UsdGeom

    if not shot.is_file():
        raise InputError(shot, "missing: bake the take first (posable bake ASSET MOTION --take NAME)")
    stage = Usd.Stage.Open(str(shot))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Body/Rig/surface"))
    if not mesh:
        raise InputError(shot, "no render mesh at /Body/Rig/surface")
    start, end = int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode())
    chosen = pick_frames(start, end, count) if frames is None else frames
    outside = [f for f in chosen if not start <= f <= end]
    if outside:
        raise InputError("--frames", f"frames {outside} are outside the take's {start}-{end}")
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
    if not np.all(counts == 4):
        raise InputError(shot, "the render mesh is expected to be all quads")
    q = indices.reshape(-1, 4)
    triangles = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    attr = mesh.GetPointsAttr()
    points = [np.asarray(attr.Get(float(f)), dtype=np.float64) for f in chosen]
    return chosen, points, triangles, float(stage.GetFramesPerSecond())


def take_contact_sheet(asset_dir: Path, take: str, frames: list[int] | None = None, count: int = 8,
                       columns: int = 4, panel: tuple[int, int] = PANEL) -> NDArray[np.uint8]:
    """The contact sheet ``(H, W, 3)`` uint8 of ``frames`` of the take (``count`` evenly spread when None)."""
    from pipeline.formats.images import contact_sheet
    from pipeline.pictures.render import look_at, render_mesh

    chosen, points, triangles, fps = read_take_frames(shot_path(asset_dir, take), frames, count)
    allp = np.concatenate(points)[::11]
    centre = 0.5 * (allp.min(axis=0) + allp.max(axis=0))
    back = np.asarray(VIEW, dtype=np.float64)
    back /= np.linalg.norm(back)
    probe = look_at(centre + back, centre, width=panel[0], height=panel[1])
    tan_v = np.tan(np.radians(probe.fov_deg) / 2)
    tan_h = tan_v * panel[0] / panel[1]
    rel = allp - centre
    need = np.maximum(np.abs(rel @ probe.right) * 1.06 / tan_h, np.abs(rel @ probe.up) * 1.06 / tan_v)
    camera = look_at(centre + max(float((rel @ back + need).max()), 1e-3) * back, centre, width=panel[0],
                     height=panel[1])
    images = [render_mesh(p, triangles, camera) for p in points]
    labels = [f"{take} frame {f} ({(f - chosen[0]) / fps:.2f} s)" if fps > 0 else f"frame {f}" for f in chosen]
    return contact_sheet(images, min(columns, len(images)), labels)
