"""Pictures of the posable body (paper Fig. 6, 7 and 8), and its error against a virtual session's truth.

:func:`body_pictures` writes, for a built asset (through the displace stage):

- ``body_blend_weights.png`` (Fig. 6): the body in an arm, a shoulder and a torso example pose, each coloured by
  that data set's blending weight (white 0, the set's colour 1), and a combined pose with the mirrored right
  arm and shoulder coloured by all three (arm green, shoulder gold, torso blue, mixed by weight);
- ``body_interpolation.png`` (Fig. 7): in grey, the k-NN body at poses between the reference pose and an arm
  example (top) and a shoulder example (bottom); in red at the right, the ``static`` body at the last pose
  (the reference scan's displacements on the posed template), which misses what the examples add;
- ``body_error.png`` (with ``truth_dir``): a held-out pose solved from its markers, the ``static`` and ``knn``
  bodies coloured by their distance to the true surface (0 to 10 mm);
- ``body_edits.png`` (Fig. 8): the body as scanned, with the forearms 6 cm shorter, 20 % thinner and 44 %
  fatter.

Rendering is :mod:`pipeline.pictures.render`'s CPU ray casting, at subdivision level 4 (25k samples; the body's own
level when it is coarser, i.e. the atlas level of the asset); labels are drawn by
:func:`pipeline.formats.images.contact_sheet`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from pipeline.formats.images import contact_sheet, write_png
from pipeline.pictures.render import Camera, look_at, render_mesh

LEVEL = 4
PANEL = (640, 360)
"""Pixels of one panel (width, height): the arms reach out to the sides."""
DATASET_COLOURS = {"arm": (70, 165, 80), "shoulder": (225, 170, 40), "torso": (60, 110, 200)}
"""sRGB of each data set at weight 1 (the cage picture's hues, stronger)."""
if TYPE_CHECKING:
    from pipeline.body.model import PosableBody

STATIC_COLOUR = (200, 60, 55)
ERROR_MAX_MM = 10.0


def _uniform(n: int, colour: tuple[int, int, int]) -> NDArray[np.uint8]:
    return np.tile(np.asarray(colour, dtype=np.uint8), (n, 1))


def _mix(weights: NDArray[np.float64], colours: list[tuple[int, int, int]], white: bool) -> NDArray[np.uint8]:
    """Per-sample colours ``(N, 3)`` from weights ``(K, N)`` (summing to <= 1) of ``K`` colours; the rest is white
    when ``white`` (so weight 0 reads as white), else the weights are normalised."""
    c = np.asarray(colours, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if white:
        rgb = w.T @ c + (1.0 - w.sum(axis=0))[:, None] * 255.0
    else:
        rgb = (w / np.maximum(w.sum(axis=0), 1e-12)).T @ c
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def heat_colours(values_mm: NDArray[np.float64], vmax_mm: float = ERROR_MAX_MM) -> NDArray[np.uint8]:
    """sRGB ``(N, 3)`` of distances in mm: dark blue at 0, through cyan, green and yellow, to red at ``vmax_mm``."""
    stops = np.array([[30, 40, 140], [40, 150, 210], [90, 190, 100], [240, 210, 60], [210, 40, 40]], dtype=float)
    t = np.clip(np.asarray(values_mm, dtype=float) / vmax_mm, 0.0, 1.0) * (len(stops) - 1)
    i = np.minimum(t.astype(int), len(stops) - 2)
    f = (t - i)[:, None]
    return np.rint(stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


def _colour_bar(width: int, vmax_mm: float) -> NDArray[np.uint8]:
    """A horizontal legend ``(28, width, 3)`` of :func:`heat_colours` from 0 to ``vmax_mm``, with ticks."""
    bar = np.full((28, width, 3), 255, dtype=np.uint8)
    ramp = heat_colours(np.linspace(0.0, vmax_mm, width - 20), vmax_mm)
    bar[4:20, 10:width - 10] = ramp[None]
    for k in range(int(vmax_mm) + 1):
        x = 10 + round(k / vmax_mm * (width - 21))
        bar[20:26, x] = 40
    return bar


def _camera(points: list[NDArray[np.float64]], view: str | tuple[float, float, float], size: tuple[int, int],
            margin: float = 1.06) -> Camera:
    """A camera looking along ``-view`` (a :data:`pipeline.pictures.render.VIEWS` name or a direction towards the
    camera) at the centre of ``points``, just far enough back that every point is in the picture (with ``margin``)."""
    from pipeline.pictures.render import VIEWS

    allp = np.concatenate(points)[::7]
    centre = 0.5 * (allp.min(axis=0) + allp.max(axis=0))
    back = np.asarray(VIEWS[view] if isinstance(view, str) else view, dtype=np.float64)
    back /= np.linalg.norm(back)
    probe = look_at(centre + back, centre, width=size[0], height=size[1])
    tan_v = np.tan(np.radians(probe.fov_deg) / 2)
    tan_h = tan_v * size[0] / size[1]
    rel = allp - centre
    need = np.maximum(np.abs(rel @ probe.right) * margin / tan_h, np.abs(rel @ probe.up) * margin / tan_v)
    distance = max(float((rel @ back + need).max()), 1e-3)
    return look_at(centre + distance * back, centre, width=size[0], height=size[1])


def _render(points: NDArray[np.float64], triangles: NDArray[np.int64], camera: Camera,
            colours: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
    return render_mesh(points, triangles, camera, colours=colours, colours_on="vertices")


def farthest_example(body: PosableBody, dataset: str) -> str:
    """The example of ``dataset`` whose pose is farthest from the reference pose (in the data set's distance)."""
    from pipeline.core import posespace as ps

    g = next((g for g in body.groups if g.dataset == dataset and not g.mirrored), None)
    if g is None or len(g.examples) < 2:
        return body.reference
    d = ps.pose_distances(ps.PoseFeatures(g.features.quaternions[:1], g.features.angles[:1]), g.features)[0]
    return body.examples[int(g.examples[int(np.argmax(d))])]


def blend_picture(body: PosableBody, size: tuple[int, int] = PANEL) -> NDArray[np.uint8]:
    """Fig. 6: three example poses coloured by their data set's weight and a combined pose by all three."""
    from pipeline.body.data import DATASETS

    tri = body.triangles(body.level)
    weights = body.blend_weights(body.level)
    per_set = np.stack([sum((weights[i] for i, g in enumerate(body.groups) if g.dataset == ds),
                            np.zeros(weights.shape[1])) for ds in DATASETS])
    share = per_set / np.maximum(per_set.sum(axis=0), 1e-12)  # the delta blend's ramps overlap: shown as shares
    picks = {ds: farthest_example(body, ds) for ds in DATASETS}
    poses = [body.example_pose(picks[ds], rebase=True) for ds in DATASETS]
    arm, shoulder = poses[0], poses[1]
    # The combined pose: the left arm's and the torso's example, and on the right the shoulder example mirrored.
    names = list(body.joint_names)
    combined = body.rest_pose()
    for j, n in enumerate(names):
        if n.startswith("l_"):
            combined.rotations[0, j], combined.angles[0, j] = arm.rotations[0, j], arm.angles[0, j]
        elif n in ("waist", "abdomen"):
            combined.rotations[0, j] = poses[2].rotations[0, j]
    mirrored = body.mirror_pose(shoulder)
    for j, n in enumerate(names):
        if n.startswith("r_"):
            combined.rotations[0, j], combined.angles[0, j] = mirrored.rotations[0, j], mirrored.angles[0, j]
    surfaces = [body.evaluate(p, body.level) for p in (*poses, combined)]
    camera = _camera(surfaces, "front", size)
    panels = []
    for k, ds in enumerate(DATASETS):
        colours = _mix(share[k:k + 1], [DATASET_COLOURS[ds]], white=True)
        panels.append(_render(surfaces[k], tri, camera, colours))
    panels.append(_render(surfaces[3], tri, camera, _mix(share, [DATASET_COLOURS[d] for d in DATASETS], False)))
    labels = [f"arm weight ({picks['arm']})", f"shoulder weight ({picks['shoulder']})",
              f"torso weight ({picks['torso']})", "all three; the right shoulder mirrored from the left"]
    return contact_sheet(panels, 2, labels)


def interpolation_picture(body: PosableBody, size: tuple[int, int] = (420, 420), steps: int = 4) -> NDArray[np.uint8]:
    """Fig. 7: k-NN bodies from the reference pose to an arm example and to a shoulder example, with the static
    body (red) at the last pose of each row."""
    from pipeline.body.poses import interpolate_poses

    tri = body.triangles(body.level)
    rest = body.rest_pose()
    bind, _, _ = body.subdivision.limit(body.cage_points, body.level)
    rows, labels = [], []
    for ds, view in (("arm", (0.45, 0.3, 1.0)), ("shoulder", (0.8, 0.35, 0.9))):
        target = farthest_example(body, ds)
        if target == body.reference:
            continue
        poses = interpolate_poses(rest, body.example_pose(target, rebase=True), np.linspace(0.0, 1.0, steps))
        surfaces = [body.evaluate(poses.scan(i), body.level, method="knn") for i in range(steps)]
        static = body.evaluate(poses.scan(steps - 1), body.level, method="static")
        # Frame the left side of the data set's region (and the arm, which the shoulder carries).
        weights = body.blend_weights(body.level)
        region = weights[[i for i, g in enumerate(body.groups) if g.dataset in (ds, "arm") and not g.mirrored]]
        keep = ((region.max(axis=0) > 0.5) | (bind[:, 1] < bind[:, 1].max() - 0.05)) & (bind[:, 0] > -0.02)
        camera = _camera([s[keep] for s in [*surfaces, static]], view, size, margin=1.08)
        for i, s in enumerate(surfaces):
            rows.append(_render(s, tri, camera))
            labels.append(f"knn, {100 * i // (steps - 1)} % to {target}")
        rows.append(_render(static, tri, camera, _uniform(len(static), STATIC_COLOUR)))
        labels.append(f"static at {target}")
    return contact_sheet(rows, steps + 1, labels)


def error_picture(body: PosableBody, truth_dir: Path, pose_name: str | None = None, size: tuple[int, int] = (560, 480)
                  ) -> NDArray[np.uint8]:
    """A held-out pose solved from its markers: static and knn coloured by distance to the true surface."""
    from pipeline.metrics.interpolation import TrueSurface
    from pipeline.metrics.truth import heldout_truth, mocap_marker_labels, subject_truth, truth_index

    index = truth_index(truth_dir)
    names = sorted(index["heldout"])
    name = pose_name or names[min(3, len(names) - 1)]
    truth = heldout_truth(truth_dir, name)
    surface = TrueSurface(np.asarray(truth["surface"], dtype=np.float64),
                          np.asarray(subject_truth(truth_dir)["triangles"], dtype=np.int64))
    pose = body.solve_poses(truth["markers"][None], mocap_marker_labels(index)).poses
    tri = body.triangles(body.level)
    panels, labels, points = [], [], []
    for method in ("static", "knn"):
        x = body.evaluate(pose, body.level, method=method)
        d = surface.distance(x) * 1000.0
        points.append((x, d, method))
    camera = _camera([p[0] for p in points], (0.45, 0.65, 0.9), size)
    for x, d, method in points:
        panels.append(_render(x, tri, camera, heat_colours(d)))
        labels.append(f"{method} at {name}: mean {d.mean():.2f} mm, 95 % {np.percentile(d, 95):.1f} mm")
    sheet = contact_sheet(panels, 2, labels)
    bar = contact_sheet([_colour_bar(sheet.shape[1] - 16, ERROR_MAX_MM)], 1,
                        [f"distance to the true surface: 0 (left) to {ERROR_MAX_MM:.0f} mm (right), a tick per mm"])
    return np.concatenate([sheet, bar], axis=0)


def edits_picture(body: PosableBody, size: tuple[int, int] = PANEL) -> NDArray[np.uint8]:
    """Fig. 8: as scanned, forearms 6 cm shorter, 20 % thinner, 44 % fatter, in one pose (an arm example's)."""
    variants = [("as scanned", body), ("forearms 6 cm shorter", body.edited({"forearm_length": -0.06})),
                ("20 % thinner", body.edited(girth=0.8)), ("44 % fatter", body.edited(girth=1.44))]
    pose = body.example_pose(farthest_example(body, "arm"), rebase=True)
    mirrored = body.mirror_pose(pose)
    names = list(body.joint_names)
    for j, n in enumerate(names):  # both arms in the pose
        if n.startswith("r_"):
            pose.rotations[0, j], pose.angles[0, j] = mirrored.rotations[0, j], mirrored.angles[0, j]
    tri = body.triangles(body.level)
    surfaces = [b.evaluate(pose, body.level) for _, b in variants]
    camera = _camera(surfaces, (0.0, 0.25, 1.0), size)
    return contact_sheet([_render(s, tri, camera) for s in surfaces], 2, [v[0] for v in variants])


def body_pictures(asset_dir: Path, out_dir: Path, truth_dir: Path | None = None) -> list[Path]:
    """Write the pictures of the module docstring into ``out_dir``; returns their paths (the error picture only
    with ``truth_dir``, a virtual session's truth folder)."""
    from pipeline.body.data import read_body_data
    from pipeline.body.model import PosableBody

    data = read_body_data(asset_dir)
    body = PosableBody(data, level=min(LEVEL, data.atlas_level))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, make in (("body_blend_weights.png", blend_picture), ("body_interpolation.png", interpolation_picture),
                       ("body_edits.png", edits_picture)):
        write_png(out_dir / name, make(body))
        written.append(out_dir / name)
    if truth_dir is not None:
        write_png(out_dir / "body_error.png", error_picture(body, Path(truth_dir)))
        written.append(out_dir / "body_error.png")
    return written
