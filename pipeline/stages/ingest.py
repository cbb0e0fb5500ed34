"""ingest (paper §2.1): each range scan of the session -> ``asset/scans/<scan>.usdc``.

Reads the PLY/OBJ as the scanner wrote it, checks it, converts the declared units to metres
and writes a ``Mesh`` with its vertex colours. Scans are independent and map through the
executor; a bad scan fails alone (nothing is written for it) and the others still finish.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.asset import Provenance, file_digest, layer_is_current, save_stage_atomically
from pipeline.builder import StageContext, StageReport
from pipeline.errors import InputError
from pipeline.executor import failures
from pipeline.formats.meshes import read_scan_mesh
from pipeline.session import ScanSpec

NAME = "ingest"
BODY_SIZE_RANGE_M = (0.2, 4.0)
"""The largest extent of a scan of (part of) a person, metres; 100x off means wrong units."""
ZERO_HEIGHT = 1e-6
"""A face lower than this times the largest coordinate has zero area (float32 resolves about 6e-8)."""


@dataclass(frozen=True)
class IngestJob:
    scan: ScanSpec
    layer: Path
    units: str
    metres_per_unit: float
    scanner: dict


def checked_scan(path: Path, points: np.ndarray, faces: np.ndarray, colours: np.ndarray | None,
                 metres_per_unit: float, units: str) -> None:
    """Raise an InputError naming ``path`` if a scan is unusable (see docs/file-formats.md)."""
    if len(points) == 0:
        raise InputError(path, "the scan has no vertices")
    if len(faces) == 0:
        raise InputError(path, "the scan has no faces (a range scan must be a mesh)")
    if colours is None:
        raise InputError(path, "the scan has no vertex colours (needed to find the markers)")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise InputError(path, f"{int(bad.sum())} vertices are NaN or infinite (first: vertex {int(np.argmax(bad))})")
    if faces.min() < 0 or faces.max() >= len(points):
        raise InputError(path, f"face indices out of range 0..{len(points) - 1}")
    corners = points[faces]
    area2 = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
    # Zero area within the coordinates' precision: a face whose height (area2 / longest edge) is under
    # ~8 float32 steps of the largest coordinate has collinear or coincident corners, its normal is noise.
    degenerate = area2 <= ZERO_HEIGHT * max(float(np.abs(points).max()), 1e-30) * longest
    if degenerate.any():
        first = int(np.argmax(degenerate))
        raise InputError(path, f"{int(degenerate.sum())} faces have zero area (first: face {first}, its corners are "
                               "collinear or coincident)")
    unique = np.unique(np.sort(faces, axis=1), axis=0)
    if len(unique) != len(faces):
        raise InputError(path, f"{len(faces) - len(unique)} faces are duplicates of others")
    size = float(np.ptp(points, axis=0).max()) * metres_per_unit
    lo, hi = BODY_SIZE_RANGE_M
    if size > 10 * hi or size < lo / 10:
        hint = "the scan looks like it is in millimetres or centimetres" if size > hi else "the scan looks too small"
        raise InputError(path, f"scan is {size:.3g} m across in the declared units '{units}'; {hint} "
                               f"(expected {lo}-{hi} m): fix 'units' in session.toml")


def _ingest_one(job: IngestJob) -> dict:
    from pipeline.usd.scans import scan_stage

    source = read_scan_mesh(job.scan.file)
    checked_scan(job.scan.file, source.points, source.faces, source.colours, job.metres_per_unit, job.units)
    metadata = {"name": job.scan.name, "dataset": job.scan.dataset, "source": job.scan.file.name,
                "sourceDigest": file_digest(job.scan.file), "units": job.units, **job.scanner}
    if job.scan.date:
        metadata["date"] = job.scan.date
    stage = scan_stage(job.scan.name, source.points * job.metres_per_unit, source.faces, source.colours, metadata)
    save_stage_atomically(stage, job.layer, _provenance(job))
    return {"scan": job.scan.name, "points": len(source.points), "faces": len(source.faces)}


def _provenance(job: IngestJob) -> Provenance:
    return Provenance(NAME, {"units": job.units, "scanner": job.scanner, "dataset": job.scan.dataset,
                             "date": job.scan.date}, {job.scan.file.name: file_digest(job.scan.file)})


def run(context: StageContext) -> StageReport:
    session = context.session
    scanner = {"scanner": session.scanner.model, "pitchHorizontalMm": session.scanner.pitch_horizontal_mm,
               "pitchVerticalMm": session.scanner.pitch_vertical_mm}
    jobs = [IngestJob(scan, context.layout.scan_layer(scan.name), session.units, session.metres_per_unit, scanner)
            for scan in session.scans]
    todo = [job for job in jobs if not layer_is_current(job.layer, _provenance(job))]
    outcomes = context.executor.map(_ingest_one, todo, label=f"ingest {len(todo)} scans")
    if errors := failures(outcomes):
        more = f" ({len(errors) - 1} more scans failed)" if len(errors) > 1 else ""
        raise InputError(errors[0].where, errors[0].what + more)
    skipped = len(jobs) - len(todo)
    points = sum(o.value["points"] for o in outcomes)
    return StageReport(NAME, "ran" if todo else "skipped",
                       f"{len(todo)} scans written ({points} points), {skipped} up to date")
