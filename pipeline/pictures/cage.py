"""Pictures of the control cage (paper Fig. 3b/c): the scan with the cage's control net, beside the limit surface.

:func:`cage_picture` poses ``template/cage.usda`` into a scan's solved pose and draws two panels side by side:
the scan in its recorded colours with the control net over it (edges as dotted lines, control points as discs),
and the Catmull-Clark limit surface at level 3 with its control faces in a checkerboard tinted by data set
(torso blue, shoulder gold, arm green, overlaps in between), with the same net. Shading and visibility are
:mod:`pipeline.pictures.render`'s (CPU ray casting); net elements behind a surface are hidden.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.pictures.render import VIEWS, depth_image, frame_bounds, overlay_points, render_mesh

DATASET_COLOURS = {"torso": (120, 160, 215), "shoulder": (230, 190, 80), "arm": (120, 190, 120)}
"""sRGB tint of each data set's faces; a face in several sets gets their mean."""
NET_COLOUR = (190, 30, 40)
LEVEL = 3
_NET_DEPTH_TOLERANCE = 0.025  # metres: the control net floats up to ~2 cm outside the surfaces it is drawn on


def _checker(faces: NDArray[np.int64]) -> NDArray[np.int64]:
    """(F,) 0/1 per control face, alternating across shared edges where the mesh allows (breadth first)."""
    edge_faces: dict[tuple[int, int], list[int]] = {}
    for f, quad in enumerate(faces.tolist()):
        for k in range(4):
            a, b = quad[k], quad[(k + 1) % 4]
            edge_faces.setdefault((min(a, b), max(a, b)), []).append(f)
    colour = np.full(len(faces), -1, dtype=np.int64)
    for seed in range(len(faces)):
        if colour[seed] >= 0:
            continue
        colour[seed] = 0
        queue = deque([seed])
        while queue:
            f = queue.popleft()
            quad = faces[f].tolist()
            for k in range(4):
                a, b = quad[k], quad[(k + 1) % 4]
                for g in edge_faces[(min(a, b), max(a, b))]:
                    if colour[g] < 0:
                        colour[g] = 1 - colour[f]
                        queue.append(g)
    return colour


def _net_points(points: NDArray[np.float64], faces: NDArray[np.int64], spacing: float) -> NDArray[np.float64]:
    """Points every ``spacing`` metres along each cage edge (a dotted line drawn with discs)."""
    edges = np.unique(np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2), axis=1), axis=0)
    out = []
    for a, b in edges:
        n = max(2, int(np.linalg.norm(points[b] - points[a]) / spacing) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        out.append(points[a] + t * (points[b] - points[a]))
    return np.concatenate(out)


def _draw_net(image: NDArray[np.uint8], camera, points: NDArray[np.float64], faces: NDArray[np.int64],
              depth: NDArray[np.float64], width: int) -> NDArray[np.uint8]:
    spacing = float(np.ptp(points, axis=0).max()) / (0.8 * width)  # about a pixel and a half apart
    colour = np.asarray(NET_COLOUR, dtype=np.uint8)
    image = overlay_points(image, camera, _net_points(points, faces, spacing), colour, radius_px=max(1.0, width / 500),
                           depth=depth, depth_tolerance=_NET_DEPTH_TOLERANCE)
    return overlay_points(image, camera, points, colour, radius_px=max(2.0, width / 200), depth=depth,
                          depth_tolerance=_NET_DEPTH_TOLERANCE)


def posed_example_cage(layout: Any, scan: str, needs: tuple[Path, str]) -> tuple[Any, NDArray[np.float64]]:
    """The asset's cage (``template/cage.usda``, read) and its control points ``(C, 3)`` metres posed in ``scan``'s
    solved pose; ``needs``: one more input the picture reads and the stage that writes it, checked with the cage
    and the rig (an InputError names the first that is missing, or a scan without a solved pose)."""
    from pipeline.core.cage import posed_cage
    from pipeline.usd.cage import read_cage
    from pipeline.usd.skeleton import read_skeleton

    for path, stage in ((layout.cage_layer, "template"), (layout.skeleton_layer, "solve"), needs):
        if not path.is_file():
            raise InputError(path, f"missing: run the {stage} stage first")
    cage = read_cage(layout.cage_layer)
    poses = read_skeleton(layout.skeleton_layer).poses
    if scan not in poses:
        raise InputError(layout.skeleton_layer, f"no solved pose for scan '{scan}'")
    return cage, posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, poses[scan].frames)


def cage_picture(asset_dir: str | Path, scan: str, view: str = "front", width: int = 1200) -> NDArray[np.uint8]:
    """The cage in ``scan``'s pose: ``(H, W, 3) uint8``, scan and net on the left, limit surface and net on the right.

    ``asset_dir``: a built asset (template stage done); ``scan``: a scan of its session; ``view``: one of
    :data:`pipeline.pictures.render.VIEWS`; ``width``: pixels of the whole picture (each panel is half).
    """
    from pipeline.asset import AssetLayout
    from pipeline.core.subdivision import Subdivision
    from pipeline.usd.scans import read_scan_layer

    if view not in VIEWS:
        raise InputError("--view", f"unknown view '{view}' (known: {', '.join(VIEWS)})")
    layout = AssetLayout(Path(asset_dir).resolve())
    cage, points = posed_example_cage(layout, scan, (layout.scan_layer(scan), "ingest"))
    scan_points, scan_faces, scan_colours, _ = read_scan_layer(layout.scan_layer(scan))

    subdivision = Subdivision(np.full(len(cage.faces), 4), cage.faces.ravel(), len(points))
    surface, _, quads = subdivision.limit(points, LEVEL)
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    tint = np.array([np.mean([DATASET_COLOURS[d] for d in sets], axis=0) for sets in cage.face_datasets])
    shade = np.where(_checker(cage.faces) == 0, 1.0, 0.72)[:, None]
    face_colour = np.clip(tint * shade, 0, 255).astype(np.uint8)
    per_quad = np.repeat(face_colour, 4**LEVEL, axis=0)  # level-L quads come in control-face order
    triangle_colour = np.concatenate([per_quad, per_quad])

    half = max(2, width // 2)
    height = round(half * 0.75)
    everything = np.concatenate([scan_points, surface])
    camera = frame_bounds(everything.min(axis=0), everything.max(axis=0), view, width=half, height=height)
    left = render_mesh(scan_points, scan_faces, camera, colours=scan_colours, colours_on="vertices")
    left = _draw_net(left, camera, points, cage.faces, depth_image(scan_points, scan_faces, camera), half)
    right = render_mesh(surface, triangles, camera, colours=triangle_colour, colours_on="faces")
    right = _draw_net(right, camera, points, cage.faces, depth_image(surface, triangles, camera), half)
    return np.concatenate([left, right], axis=1)
