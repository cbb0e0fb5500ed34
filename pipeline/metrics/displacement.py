"""The displacement section: each example's displaced surface against the scan's true surface.

An example (``displacement/<scan>.exr``) is read back onto the level-``L`` samples of the template posed with the
scan's solved frames (:func:`pipeline.stages.displace.example_samples`; the atlas maps exactly onto those
samples), displaced along the limit normals, and each displaced sample's distance to the true surface of the scan
(``truth/scans/<scan>.npz`` ``surface`` with the triangles of ``truth/subject.npz``) is measured
(:func:`pipeline.core.closest.distance_to_mesh`). Samples with coverage 1 are *measured* (the ray hit the scan),
the others *filled* (the thin plate of eq. 4). The headline figures are over what the posable body reads
(:func:`section`); ``*_all_mm`` over everything.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.asset import AssetLayout
from pipeline.metrics.truth import scan_truth, subject_truth
from pipeline.session import Session

NAME = "displacement"


def needs(layout: AssetLayout, session: Session) -> Path:
    return layout.examples_layer


def displaced_errors(positions: ArrayLike, normals: ArrayLike, displacement: ArrayLike, truth_vertices: ArrayLike,
                     truth_triangles: ArrayLike) -> NDArray[np.float64]:
    """(N,) metres: the distance from each displaced sample ``positions + displacement * normals`` to the true
    surface ``(truth_vertices (V, 3), truth_triangles (T, 3))``."""
    from pipeline.core.closest import distance_to_mesh

    p = np.asarray(positions, dtype=np.float64)
    n = np.nan_to_num(np.asarray(normals, dtype=np.float64))
    d = np.asarray(displacement, dtype=np.float64)
    distance, _ = distance_to_mesh(p + d[:, None] * n, np.asarray(truth_vertices, dtype=np.float64),
                                   np.asarray(truth_triangles, dtype=np.int64))
    return distance


def _stats(errors_m: NDArray[np.float64]) -> dict[str, float | None]:
    """``{mean, median, p95}`` in millimetres; None for no samples."""
    if not len(errors_m):
        return {"mean": None, "median": None, "p95": None}
    mm = errors_m * 1000.0
    return {"mean": float(mm.mean()), "median": float(np.median(mm)), "p95": float(np.percentile(mm, 95))}


def sample_parts(faces: NDArray[np.int64], point_names: Sequence[str], grids: NDArray[np.int64]
                 ) -> tuple[NDArray[np.int64], list[str]]:
    """Which part of the body each level-``L`` sample is on: ``(part (N_L,) int, names)``.

    A control face's part is the ``+``-joined sorted ring names of its corners (``ring.point`` names of
    ``upper_body/cage.toml``: ``l_hand``, ``l_hand+l_wrist``, ``chest+l_deltoid`` ...); a sample on a border
    between faces takes one of them. ``grids``: :meth:`~pipeline.core.subdivision.Subdivision.face_grids`.
    """
    labels = ["+".join(sorted({point_names[i].split(".")[0] for i in face})) for face in faces]
    names = sorted(set(labels))
    face_part = np.array([names.index(label) for label in labels], dtype=np.int64)
    part = np.zeros(int(grids.max()) + 1, dtype=np.int64)
    part[grids.reshape(len(faces), -1)] = face_part[:, None]
    return part, names


def summarise(per_example: dict[str, tuple[NDArray[np.float64], NDArray[np.bool_]]],
              parts: tuple[NDArray[np.int64], list[str]] | None = None,
              excluded: dict[str, tuple[str, ...]] | None = None,
              read: dict[str, NDArray[np.bool_]] | None = None) -> dict[str, Any]:
    """The section's figures from each example's ``(errors (N,) metres, measured (N,) bool)`` (see :func:`section`);
    with ``parts`` (:func:`sample_parts`), also ``per_part``. The pooled figures and ``per_part`` leave out the
    ``excluded`` examples (``scan -> joints`` whose pose the solve could not determine) and, where ``read`` gives an
    example's ``(N,) bool`` samples that the body reads (:meth:`pipeline.body.model.PosableBody.example_support`), the
    samples outside them; ``*_all_mm`` pool every sample of every example; ``per_scan`` is over whole examples."""
    excluded = excluded or {}
    read = read or {}
    coverage = {name: float(m.mean()) for name, (_, m) in per_example.items()}
    used = {name: em for name, em in per_example.items() if name not in excluded}
    everywhere = {name: np.ones(len(m), dtype=bool) for name, (_, m) in per_example.items()}
    kept = {name: read.get(name, everywhere[name]) for name in per_example}

    def pooled(examples: dict[str, tuple[NDArray[np.float64], NDArray[np.bool_]]], want: bool,
               where: dict[str, NDArray[np.bool_]]) -> NDArray[np.float64]:
        if not examples:
            return np.zeros(0)
        return np.concatenate([e[(m == want) & where[name]] for name, (e, m) in examples.items()])

    measured, filled = pooled(used, True, kept), pooled(used, False, kept)
    per_scan = {}
    for name, (e, m) in per_example.items():
        ms, fs = _stats(e[m]), _stats(e[~m])
        per_scan[name] = {"coverage": coverage[name], "measured_mean_mm": ms["mean"], "measured_p95_mm": ms["p95"],
                          "filled_mean_mm": fs["mean"], "filled_p95_mm": fs["p95"],
                          "filled_max_mm": float(e[~m].max() * 1000.0) if (~m).any() else None}
    values = [coverage[name] for name in used]
    out_parts: dict[str, Any] = {}
    if parts is not None and used:
        part, names = parts
        errors = np.stack([e for e, _ in used.values()])
        seen = np.stack([m for _, m in used.values()])
        inside = np.stack([kept[name] for name in used])
        total_filled = float(errors[~seen & inside].sum()) or 1.0
        for k, name in enumerate(names):
            e, m, r = errors[:, part == k], seen[:, part == k], inside[:, part == k]
            out_parts[name] = {"coverage": float(m.mean()), "read_share": float(r.mean()),
                               "measured_mean_mm": _stats(e[m & r])["mean"],
                               "filled_mean_mm": _stats(e[~m & r])["mean"],
                               "filled_error_share": float(e[~m & r].sum()) / total_filled}
    return {
        "coverage": {"mean": float(np.mean(values)) if values else None,
                     "min": float(np.min(values)) if values else None},
        "measured_error_mm": _stats(measured),
        "filled_error_mm": _stats(filled),
        "samples": {"measured": len(measured), "filled": len(filled)},
        "measured_error_all_mm": _stats(pooled(per_example, True, everywhere)),
        "filled_error_all_mm": _stats(pooled(per_example, False, everywhere)),
        "read_share": float(np.mean(np.concatenate([kept[name] for name in used]))) if used else None,
        "excluded": {name: list(joints) for name, joints in excluded.items() if name in per_example},
        "per_scan": per_scan,
        **({"per_part": out_parts} if parts is not None else {}),
    }


def section(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
    """Every example's displaced surface against the true surface of its scan.

    ``coverage`` {``mean``, ``min``}: share of measured samples per example; ``measured_error_mm`` {``mean``,
    ``median``, ``p95``}: distance from the displaced surface to the true surface at measured samples, pooled over
    all examples; ``filled_error_mm`` {``mean``, ``median``, ``p95``}: the same at filled samples; ``samples``
    {``measured``, ``filled``}: how many; ``per_scan.<scan>``: ``coverage``, ``measured_mean_mm``, ``measured_p95_mm``,
    ``filled_mean_mm``, ``filled_p95_mm``, ``filled_max_mm``; ``per_part.<part>`` (:func:`sample_parts`, pooled over
    the examples): ``coverage``, ``measured_mean_mm``, ``filled_mean_mm``, ``filled_error_share`` (its share of
    the summed filled error: where the filled error comes from).

    The pooled figures (coverage, errors, parts) are over the examples the posable body uses: an example whose
    pose the solve could not determine on its own data set's joints (too few markers seen,
    :func:`pipeline.body.model.undetermined_examples`) is listed in ``excluded`` (``scan -> joints``) and left out of
    them, as the body leaves it out of its data set; its displacement there was cast from a guessed pose.
    They are also over the samples the body reads from each example (``read_share`` of them;
    :meth:`~pipeline.body.model.PosableBody.example_support`): a torso scan's arms and a left-arm scan's right arm
    are displaced and stored like the rest but no pose of the body shows them (eq. 6 blends each data set over
    its own region, and the right side reads the left's mirror), so their error cannot reach the model.
    ``measured_error_all_mm`` and ``filled_error_all_mm`` pool every sample of every example; ``per_scan`` lists
    every example, whole. ``per_part`` adds ``read_share``, the share of the part's samples read.
    """
    from pipeline.body.data import underdetermined_pairs
    from pipeline.body.model import PosableBody, undetermined_examples
    from pipeline.stages.displace import cage_subdivision, example_samples
    from pipeline.usd.cage import read_cage
    from pipeline.usd.skeleton import read_skeleton

    cage = read_cage(layout.cage_layer)
    rig = read_skeleton(layout.skeleton_layer)
    triangles = subject_truth(truth_dir)["triangles"]
    per_example = {}
    level = None
    for scan in session.scans:
        ex = example_samples(layout, scan.name, cage, rig)
        truth = scan_truth(truth_dir, scan.name)["surface"]
        errors = displaced_errors(ex["positions"], ex["normals"], ex["displacement"], truth, triangles)
        per_example[scan.name] = (errors, ex["measured"])
        level = ex["level"]
    excluded = undetermined_examples({s.name: s.dataset for s in session.scans},
                                     underdetermined_pairs(rig.report.underdetermined))
    if level is None:
        return summarise(per_example, excluded=excluded)
    body = PosableBody.load(layout.root)
    read = dict(zip(body.examples, body.example_support(), strict=True))
    grids = cage_subdivision(cage.faces, len(cage.points)).face_grids(level)
    return summarise(per_example, sample_parts(cage.faces, cage.point_names, grids), excluded, read)


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    everything = s.get("filled_error_all_mm", {})
    return [("displacement coverage mean / min", f"{s['coverage']['mean']:.3f} / {s['coverage']['min']:.3f}"),
            ("displaced surface error, measured, mean / p95 (mm)",
             f"{_mm(s['measured_error_mm']['mean'])} / {_mm(s['measured_error_mm']['p95'])}"),
            ("displaced surface error, filled, mean / p95 (mm)",
             f"{_mm(s['filled_error_mm']['mean'])} / {_mm(s['filled_error_mm']['p95'])}"),
            ("samples the body reads (share)", "-" if s.get("read_share") is None else f"{s['read_share']:.3f}"),
            ("filled, every sample of every example, mean / p95 (mm)",
             f"{_mm(everything.get('mean'))} / {_mm(everything.get('p95'))}"),
            ("examples left out (pose undetermined)", f"{len(s.get('excluded', {}))}")]
