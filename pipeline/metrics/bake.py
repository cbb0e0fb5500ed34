"""The bake section: baked takes of the virtual session's motion against its true surfaces (``posable bake``).

The virtual session's motion take (:mod:`pipeline.synth.motion`: ``motion/<take>.bvh`` and ``.trc``) has true
surfaces at a few frames (``truth/motion/<take>.npz``: ``surface_frames``, ``surfaces``). A take of the asset,
``anim/<name>/``, is measured when it was baked from one of those motion files (its chunks' provenance records
the motion file's digest), from the asset as it is now (the chunks' records of the asset's layers are current)
and stitched (``shot.usda``). Its render mesh is read through the shot, as a DCC plays it (value clips over the
composed asset), at each true frame the shot covers, and every point is measured to the closest point of the
true surface, as the interpolation section measures the body (:class:`~pipeline.metrics.interpolation
.TrueSurface`, :func:`~pipeline.metrics.interpolation.sample_regions`): everything the cage covers, both
sides, hands included, at the asset's surface level. When no take qualifies the section says why (``skipped``).
Keys: docs/metrics.md.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.asset import AssetLayout, file_digest, read_layer_stamp
from pipeline.metrics.interpolation import TrueSurface, distance_stats, sample_regions
from pipeline.metrics.truth import motion_takes, motion_truth, subject_truth
from pipeline.session import Session

NAME = "bake"
MOTION_SUFFIXES = (".bvh", ".trc", ".c3d")
"""The motion files of a virtual take that a bake may have played (``motion/<take><suffix>``)."""


def needs(layout: AssetLayout, session: Session) -> Path:
    """The composed asset's payload: a take can be baked once it exists (the section says when none was)."""
    return layout.root / "payload.usdc"


def _motion_files(session: Session, truth_dir: Path, take: str) -> dict[str, tuple[str, str]]:
    """``{digest: (kind, path)}`` of the virtual take's motion files, in the session's ``motion/`` (and beside
    ``truth_dir`` when it is another folder)."""
    out: dict[str, tuple[str, str]] = {}
    for folder in dict.fromkeys((Path(session.root) / "motion", Path(truth_dir).parent / "motion")):
        for suffix in MOTION_SUFFIXES:
            path = folder / f"{take}{suffix}"
            if path.is_file():
                out.setdefault(file_digest(path), (suffix[1:], str(path)))
    return out


def _baked_takes(layout: AssetLayout, motions: dict[str, tuple[str, str, str]]
                 ) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """The takes under ``anim/`` to measure (``name``, ``motion``, ``kind``, ``first``, ``last``, ``shot``) and,
    per take not measured, why. ``motions``: ``{digest: (virtual take, kind, path)}``."""
    from pipeline.stages.bake import asset_inputs, find_chunks

    anim = layout.root / "anim"
    folders = sorted(p for p in anim.iterdir() if p.is_dir()) if anim.is_dir() else []
    current = asset_inputs(layout) if folders else {}
    takes: list[dict[str, Any]] = []
    reasons: dict[str, str] = {}
    for folder in folders:
        name = folder.name
        shot, stitched = folder / "shot.usda", read_layer_stamp(folder / f"{name}.usda")
        if not shot.is_file() or stitched is None:
            reasons[name] = ("not stitched (no shot.usda): run 'posable bake ... --stitch'" if find_chunks(folder, name)
                             else "nothing baked")
            continue
        chunk_stamps = [read_layer_stamp(folder / chunk) for chunk in sorted(stitched.get("inputs", {}))]
        if not chunk_stamps or any(s is None for s in chunk_stamps):
            reasons[name] = "a chunk the shot plays is missing or unreadable: bake the take again"
            continue
        digests = {s["inputs"].get("motion") for s in chunk_stamps}
        found = motions.get(next(iter(digests))) if len(digests) == 1 else None
        if found is None:
            reasons[name] = "baked from another motion than the virtual session's take"
            continue
        stale = sorted(k for k, v in current.items() if any(s["inputs"].get(k) != v for s in chunk_stamps))
        if stale:
            reasons[name] = f"baked from an earlier build of the asset ({', '.join(stale)} changed since): rebake it"
            continue
        config = json.loads(stitched["config"])
        takes.append({"name": name, "motion": found[0], "kind": found[1], "first": int(config["first"]),
                      "last": int(config["last"]), "shot": shot})
    return takes, reasons


def read_points(shot: Path, frames: list[int]) -> list[NDArray[np.float64]]:
    """The render mesh's points ``(N, 3)`` at ``frames``, as the shot plays them (its value clips)."""
    from pxr import Usd

    from pipeline.usd.composed import SURFACE
    from pipeline.usd.schemas import register_schemas

    register_schemas()
    stage = Usd.Stage.Open(str(shot))
    attr = stage.GetPrimAtPath(SURFACE).GetAttribute("points")
    return [np.asarray(attr.Get(Usd.TimeCode(float(f))), dtype=np.float64) for f in frames]


def measure(points: list[NDArray[np.float64]], surfaces: list[TrueSurface], regions: dict[str, NDArray[np.bool_]],
            frames: list[int]) -> dict[str, Any]:
    """The errors of ``points`` (one ``(N, 3)`` per frame) against ``surfaces``: ``mean_mm``, ``p95_mm``,
    ``max_mm`` pooled over the frames' points, ``regions.<region>`` the same over a region's points,
    ``per_frame.<frame>`` the mean, ``frames`` how many, ``frame_numbers``."""
    distances = [s.distance(p) for p, s in zip(points, surfaces, strict=True)]
    return {**distance_stats(np.concatenate(distances)),
            "regions": {r: distance_stats(np.concatenate([d[mask] for d in distances])) for r, mask in regions.items()},
            "per_frame": {str(f): float(d.mean() * 1000.0) for f, d in zip(frames, distances, strict=True)},
            "frames": len(frames), "frame_numbers": [int(f) for f in frames]}


def section(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
    """Every current, stitched take of the asset baked from the virtual session's motion, at the take's true
    frames (module docstring; docs/metrics.md).

    ``takes.<name>``: ``motion`` (the virtual take), ``kind`` (``bvh``, ``trc``), ``mean_mm``, ``p95_mm``,
    ``max_mm``, ``regions.<region>``, ``per_frame.<frame>`` (mean mm), ``frames``, ``frame_numbers``;
    ``not_measured.<name>``: why a take under ``anim/`` was left out; ``skipped``: why nothing was measured (only
    then); ``level``, ``samples``: the render surface's.
    """
    from pipeline.body.model import PosableBody
    from pipeline.stages.bake import asset_settings

    settings = asset_settings(layout)
    out: dict[str, Any] = {"takes": {}, "not_measured": {}, "level": settings["level"],
                           "samples": settings["points"]}
    virtual = motion_takes(truth_dir)
    if not virtual:
        out["skipped"] = f"the truth has no motion take ({Path(truth_dir) / 'motion'}/*.npz)"
        return out
    motions = {d: (take, kind, path) for take in virtual
               for d, (kind, path) in _motion_files(session, truth_dir, take).items()}
    takes, out["not_measured"] = _baked_takes(layout, motions)
    truths = {t: motion_truth(truth_dir, t) for t in {t["motion"] for t in takes}}
    measured = []
    for take in takes:
        true_frames = [int(f) for f in truths[take["motion"]]["surface_frames"]]
        frames = [f for f in true_frames if take["first"] <= f <= take["last"]]
        if frames:
            measured.append((take, frames))
        else:
            out["not_measured"][take["name"]] = (f"its frames {take['first']}-{take['last']} hold no true surface "
                                                 f"(frames {', '.join(map(str, true_frames))})")
    if not measured:
        out["skipped"] = (f"no take of the asset was baked from the virtual take {', '.join(virtual)} and stitched "
                          f"(run 'posable bake {layout.root} {Path(session.root) / 'motion' / virtual[0]}.bvh "
                          f"--take NAME')" + (f"; not measured: {', '.join(sorted(out['not_measured']))}"
                                              if out["not_measured"] else ""))
        return out
    body = PosableBody.load(layout.root, level=settings["level"])
    regions = sample_regions(body, settings["level"])
    triangles = np.asarray(subject_truth(truth_dir)["triangles"], dtype=np.int64)
    surfaces: dict[tuple[str, int], TrueSurface] = {}
    for take, frames in measured:
        truth = truths[take["motion"]]
        index = {int(f): i for i, f in enumerate(truth["surface_frames"])}
        for f in frames:
            if (take["motion"], f) not in surfaces:
                surfaces[take["motion"], f] = TrueSurface(np.asarray(truth["surfaces"][index[f]], dtype=np.float64),
                                                          triangles)
        points = read_points(take["shot"], frames)
        if any(p.shape != (settings["points"], 3) for p in points):
            out["not_measured"][take["name"]] = "its render mesh does not have the asset's point count: rebake it"
            continue
        out["takes"][take["name"]] = {"motion": take["motion"], "kind": take["kind"],
                                      **measure(points, [surfaces[take["motion"], f] for f in frames], regions,
                                                frames)}
    if not out["takes"]:
        out["skipped"] = f"no take measured: {'; '.join(f'{k}: {v}' for k, v in sorted(out['not_measured'].items()))}"
    return out


def rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    if "skipped" in s:
        return [("baked take vs truth", f"skipped: {s['skipped']}")]
    out = []
    for name, t in sorted(s["takes"].items()):
        out.append((f"baked take {name} ({t['kind']}) mean / p95 / max (mm)",
                    f"{t['mean_mm']:.2f} / {t['p95_mm']:.2f} / {t['max_mm']:.1f} at {t['frames']} frames"))
    return out
