"""The displace stage (§4.1-§4.3): Embree ray casting, the thin-plate fill at level 5, and the whole stage.

    .venv/bin/python -m benchmarks.bench_displace [WORK] [--asset ASSET]

``run(work)`` needs a built asset up to the template stage. It takes, in order: ``asset`` if given; the paper
preset's subset session that ``bench_scans`` left in ``work`` (``paper_serial`` with its ingested, marked
``asset_serial``, copied to ``work/displace/asset`` and built up to the template); else the quick session,
synthesised and built into ``work/quick``. On the subset the stage's whole-session figure is also extrapolated to
the paper session's 97 scans (``stage.paper_session_estimate_*``: per-scan seconds times 97; the stage is
per-scan work, so this holds up to the pool's start-up).

Figures, each with its baseline run in the same process:

* ``rays_per_second_per_core``: :func:`pipeline.core.displacement.cast_displacements` from the level-5 samples of
  the posed template to one scan (two rays a sample, Embree with float64 re-intersection), the process pinned to
  one CPU; baseline a naive numpy Moeller-Trumbore caster (every ray against every triangle) on a subset of the
  rays, checked to give the same distances; ``ratio_vs_naive``. ``plain_cast_rays_per_second``: the same cast done
  plainly (a robust scene, the rays in the level-5 vertex order, the ``-n`` ray to the full
  distance), checked to give the same field, and ``ratio_vs_plain_cast``: what the ray order, the non-robust scene and
  the closest-hit cut buy. ``embree_only_rays_per_second``: Embree's traversal alone on the cast's rays in its order,
  both at full length (the binding's ceiling without the cut), and ``share_of_embree_only`` the share of the cast's
  time it takes.
* ``fill_seconds_per_scan``: the thin-plate fill (eq. 4) at level 5 of the real hole patterns of a few scans with
  one :class:`~pipeline.core.thinplate.ThinPlate` (Laplacian built once, one factorisation per hole pattern);
  baseline ``fill_seconds_per_scan_rebuilt``: a new ThinPlate per scan; ``fill_ratio_vs_rebuilt``; and
  ``refill_seconds_same_holes``: a second field on the same holes, which reuses the factorisation.
* ``stage``: the whole displace stage on the asset's session, serial and with 2 worker processes
  (``seconds_serial``, ``seconds_2workers``, ``speedup_2workers``, ``scans``, ``seconds_per_scan_*``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

PAPER_SCANS = 97
NAIVE_RAYS = 48
FILL_SCANS = 4


def _prepare(work: Path) -> tuple[Path, str]:
    """A built asset (up to the template stage) and where it came from."""
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    stages = ("ingest", "markers", "solve", "template")
    subset, marked = work / "paper_serial", work / "asset_serial"
    if (subset / "session.toml").is_file() and (marked / "posable.json").is_file():
        asset = work / "displace" / "asset"
        if not asset.exists():
            shutil.copytree(marked, asset)
        build(subset, asset, workers=2, stages=stages)
        return asset, "paper subset (bench_scans' paper_serial)"
    session, asset = work / "quick" / "session", work / "quick" / "asset"
    if not (session / "session.toml").is_file():
        synthesize(session, "quick", seed=0)
    build(session, asset, workers=2, stages=stages)
    return asset, "quick"


def _one_core() -> set[int] | None:
    """Pin this process to one CPU; returns the previous affinity (None where unsupported)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    return before


def naive_first_hits(origins: np.ndarray, directions: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
                     t_max: np.ndarray, block: int = 200_000) -> np.ndarray:
    """Nearest hit distance of each ray against every triangle (Moeller-Trumbore, numpy); inf for a miss."""
    v0 = vertices[triangles[:, 0]]
    e1 = vertices[triangles[:, 1]] - v0
    e2 = vertices[triangles[:, 2]] - v0
    best = np.full(len(origins), np.inf)
    for lo in range(0, len(triangles), block):
        a, b, c = v0[lo:lo + block], e1[lo:lo + block], e2[lo:lo + block]
        for r, (o, d) in enumerate(zip(origins, directions, strict=True)):
            p = np.cross(d, c)
            det = np.einsum("ij,ij->i", b, p)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / det
                s = o - a
                u = np.einsum("ij,ij->i", s, p) * inv
                q = np.cross(s, b)
                v = (q @ d) * inv
                t = np.einsum("ij,ij->i", c, q) * inv
            ok = (np.abs(det) > 1e-15) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= t_max[r])
            if ok.any():
                best[r] = min(best[r], float(t[ok].min()))
    return best


def _timed(call: Any) -> tuple[float, Any]:
    """Seconds per call (after a warm-up; at least 3 calls and 2 s) and the last answer."""
    answer = call()
    repeats, started = 0, time.perf_counter()
    while repeats < 3 or time.perf_counter() - started < 2.0:
        answer = call()
        repeats += 1
    return (time.perf_counter() - started) / repeats, answer


def _plain_cast(caster: Any, origins: np.ndarray, unit: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """The baseline cast: both rays of every sample to the full distance, in the samples' own order."""
    from pipeline.core.raykernels import nearer_valid_hits

    t_plus, tri_plus = caster.first_hits(origins, unit, t_max=limit)
    t_minus, tri_minus = caster.first_hits(origins, -unit, t_max=limit)
    d, _ = nearer_valid_hits(t_plus, tri_plus, t_minus, tri_minus, unit, caster.face_normals, limit, 0.0)
    return d


def bench_rays(asset: Path) -> dict[str, Any]:
    from pipeline.asset import AssetLayout
    from pipeline.core.cage import posed_cage
    from pipeline.core.displacement import cast_displacements, default_max_distance
    from pipeline.core.raycast import RayCaster
    from pipeline.core.subdivision import Subdivision
    from pipeline.session import load_session
    from pipeline.usd.cage import read_cage
    from pipeline.usd.scans import read_scan_layer
    from pipeline.usd.skeleton import read_skeleton

    layout = AssetLayout(asset)
    session = load_session(Path(json.loads(layout.record.read_text())["session"]))
    scan = next((s.name for s in session.scans if s.dataset == "arm"), session.reference_scan)
    cage = read_cage(layout.cage_layer)
    frames = read_skeleton(layout.skeleton_layer).poses[scan].frames
    sub = Subdivision(np.full(len(cage.faces), 4), cage.faces.ravel(), len(cage.points))
    posed = posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, frames)
    origins, normals, _ = sub.limit(posed, cage.atlas_level)
    limit = default_max_distance(sub, posed, cage.atlas_level)
    vertices, triangles, _, _ = read_scan_layer(layout.scan_layer(scan))
    before = _one_core()
    try:
        started = time.perf_counter()
        caster = RayCaster(vertices, triangles, robust=False)  # as cast_displacements builds it in the stage
        build_seconds = time.perf_counter() - started
        order = sub.tile_order(cage.atlas_level)  # the stage's ray order
        seconds, (d, _) = _timed(lambda: cast_displacements(origins, normals, None, None, limit, caster=caster,
                                                             order=order))
        rays = 2 * len(origins)  # along +n and -n
        unit_all = normals / np.linalg.norm(normals, axis=1, keepdims=True)
        plain_caster = RayCaster(vertices, triangles)
        plain_seconds, plain = _timed(lambda: _plain_cast(plain_caster, origins, unit_all, limit))
        # The ceiling: Embree alone (embreex's loop of rtcIntersect1) on the same rays, no re-intersection.
        queries = [{"vec_origins": origins[order].astype(np.float32),
                    "vec_directions": (sign * unit_all[order]).astype(np.float32),
                    "dists": limit[order].astype(np.float32)} for sign in (1.0, -1.0)]
        embree_seconds, _ = _timed(lambda: [caster._scene.run(**query, query="INTERSECT", output=1)
                                            for query in queries])
        rng = np.random.default_rng(0)
        pick = rng.choice(len(origins), NAIVE_RAYS, replace=False)
        unit = normals[pick] / np.linalg.norm(normals[pick], axis=1, keepdims=True)
        started = time.perf_counter()
        plus = naive_first_hits(origins[pick], unit, vertices, triangles, limit[pick])
        minus = naive_first_hits(origins[pick], -unit, vertices, triangles, limit[pick])
        naive_seconds = time.perf_counter() - started
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)
    # The naive caster knows no facing test; compare where both found the nearer hit on a front face.
    nearer = np.where(plus <= minus, plus, -minus)
    both = np.isfinite(d[pick]) & np.isfinite(nearer)
    agree = float(np.abs(d[pick][both] - nearer[both]).max()) if both.any() else None
    ours = rays / seconds
    naive = 2 * NAIVE_RAYS / naive_seconds
    if not np.array_equal(np.isnan(plain), np.isnan(d)) or np.abs(np.nan_to_num(plain - d)).max() > 1e-12:
        print(f"displace: the plain cast differs at {int((np.isnan(plain) != np.isnan(d)).sum())} of {len(d)} "
              "samples (edge leaks of the non-robust scene)", file=sys.stderr)
    return {"rays_per_second_per_core": ours, "rays": rays, "scan": scan, "scan_triangles": len(triangles),
            "bvh_build_seconds": build_seconds, "naive_rays_per_second": naive, "naive_rays": 2 * NAIVE_RAYS,
            "ratio_vs_naive": ours / naive, "naive_max_difference_m": agree,
            "plain_cast_rays_per_second": rays / plain_seconds, "ratio_vs_plain_cast": plain_seconds / seconds,
            "plain_cast_holes_differ": int((np.isnan(plain) != np.isnan(d)).sum()),
            "embree_only_rays_per_second": rays / embree_seconds, "share_of_embree_only": embree_seconds / seconds}


def bench_fill(asset: Path) -> dict[str, Any]:
    from pipeline.asset import AssetLayout
    from pipeline.core.cage import posed_cage
    from pipeline.core.displacement import cast_displacements, default_max_distance
    from pipeline.core.thinplate import ThinPlate
    from pipeline.session import load_session
    from pipeline.stages.displace import cage_subdivision
    from pipeline.usd.cage import read_cage
    from pipeline.usd.scans import read_scan_layer
    from pipeline.usd.skeleton import read_skeleton

    layout = AssetLayout(asset)
    session = load_session(Path(json.loads(layout.record.read_text())["session"]))
    cage = read_cage(layout.cage_layer)
    rig = read_skeleton(layout.skeleton_layer)
    level = cage.atlas_level
    sub = cage_subdivision(cage.faces, len(cage.points))
    fields = []
    for scan in [s.name for s in session.scans][:FILL_SCANS]:
        posed = posed_cage(cage.points, cage.joint_indices, cage.joint_weights, cage.bind, rig.poses[scan].frames)
        origins, normals, _ = sub.limit(posed, level)
        vertices, triangles, _, _ = read_scan_layer(layout.scan_layer(scan))
        d, _ = cast_displacements(origins, normals, vertices, triangles, default_max_distance(sub, posed, level))
        fields.append(d)
    faces, n = sub.faces(level), sub.vertex_count(level)
    started = time.perf_counter()
    plate = ThinPlate(faces, n)
    build_seconds = time.perf_counter() - started
    started = time.perf_counter()
    for d in fields:
        plate.fill(d)
    shared = (time.perf_counter() - started) / len(fields)
    started = time.perf_counter()
    plate.fill(np.where(np.isnan(fields[-1]), np.nan, 0.5 * np.nan_to_num(fields[-1])))
    refill = time.perf_counter() - started
    started = time.perf_counter()
    for d in fields:
        ThinPlate(faces, n).fill(d)
    rebuilt = (time.perf_counter() - started) / len(fields)
    holes = [float(np.isnan(d).mean()) for d in fields]
    return {"fill_seconds_per_scan": shared, "fill_seconds_per_scan_rebuilt": rebuilt,
            "fill_ratio_vs_rebuilt": rebuilt / shared, "refill_seconds_same_holes": refill,
            "thinplate_build_seconds": build_seconds, "fill_level": level, "fill_samples": n,
            "fill_scans": len(fields), "fill_hole_fraction_mean": float(np.mean(holes))}


def bench_stage(asset: Path) -> dict[str, Any]:
    from pipeline.asset import AssetLayout
    from pipeline.builder import StageContext
    from pipeline.executor import ProcessExecutor, SerialExecutor
    from pipeline.session import load_session
    from pipeline.stages import displace

    layout = AssetLayout(asset)
    session = load_session(Path(json.loads(layout.record.read_text())["session"]))
    out: dict[str, Any] = {"scans": len(session.scans)}
    for label, executor in (("serial", SerialExecutor()), ("2workers", ProcessExecutor(2))):
        layout.examples_layer.unlink(missing_ok=True)  # so the stage is not skipped
        started = time.perf_counter()
        report = displace.run(StageContext(layout, session, executor))
        out[f"seconds_{label}"] = time.perf_counter() - started
        out[f"seconds_per_scan_{label}"] = out[f"seconds_{label}"] / len(session.scans)
        assert report.status == "ran"
    out["speedup_2workers"] = out["seconds_serial"] / out["seconds_2workers"]
    return out


def run(work: Path | None = None, asset: Path | None = None) -> dict[str, Any]:
    work = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="posable-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    if asset is None:
        asset, source = _prepare(work)
    else:
        source = str(asset)
    asset = Path(asset).resolve()
    rays = bench_rays(asset)
    print(f"displace: {rays['rays_per_second_per_core'] / 1e6:.2f} M rays/s per core, naive numpy "
          f"{rays['naive_rays_per_second']:.1f} rays/s: ratio {rays['ratio_vs_naive']:.3g}; plain cast "
          f"{rays['plain_cast_rays_per_second'] / 1e6:.2f} M rays/s: ratio {rays['ratio_vs_plain_cast']:.2f}; "
          f"Embree alone {rays['embree_only_rays_per_second'] / 1e6:.2f} M rays/s "
          f"({rays['share_of_embree_only']:.0%} of the cast)",
          file=sys.stderr)
    fill = bench_fill(asset)
    print(f"displace: fill {fill['fill_seconds_per_scan']:.2f} s per scan at level {fill['fill_level']}, rebuilt "
          f"per scan {fill['fill_seconds_per_scan_rebuilt']:.2f} s: ratio {fill['fill_ratio_vs_rebuilt']:.2f}",
          file=sys.stderr)
    stage = bench_stage(asset)
    if stage["scans"] != PAPER_SCANS and source.startswith("paper subset"):
        for label in ("serial", "2workers"):
            stage[f"paper_session_estimate_seconds_{label}"] = stage[f"seconds_per_scan_{label}"] * PAPER_SCANS
    stage["source"] = source
    print(f"displace: stage on {stage['scans']} scans {stage['seconds_serial']:.1f} s serial, "
          f"{stage['seconds_2workers']:.1f} s with 2 workers: speedup {stage['speedup_2workers']:.2f}",
          file=sys.stderr)
    return {**rays, **fill, "stage": stage}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("work", nargs="?", type=Path)
    parser.add_argument("--asset", type=Path, help="a built asset (template stage done) to measure instead")
    args = parser.parse_args()
    print(json.dumps(run(args.work, args.asset), indent=2))
