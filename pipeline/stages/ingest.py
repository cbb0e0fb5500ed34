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
from pipeline.core.meshrepair import MeshRepair, dropped_faces, repair_faces, repair_summary, stand_ins
from pipeline.errors import InputError
from pipeline.executor import failures
from pipeline.formats.meshes import read_scan_mesh
from pipeline.session import ScanSpec

NAME = "ingest"
BODY_SIZE_RANGE_M = (0.2, 4.0)
"""The largest extent of a scan of (part of) a person, metres; 100x off means wrong units."""
MIN_BODY_POINTS = 50
"""Fewer vertices on usable faces than this cannot be a scan of (part of) a person."""


@dataclass(frozen=True)
class IngestJob:
    scan: ScanSpec
    layer: Path
    units: str
    metres_per_unit: float
    scanner: dict


def checked_scan(path: Path, points: np.ndarray, faces: np.ndarray, colours: np.ndarray | None,
                 metres_per_unit: float, units: str) -> MeshRepair:
    """The scan's defects mended (:func:`pipeline.core.meshrepair.repair_faces`: the faces kept and a count per
    defect); raise an InputError naming ``path`` if what is left cannot be a body (see docs/file-formats.md)."""
    if len(points) == 0:
        raise InputError(path, "the scan has no vertices")
    if len(faces) == 0:
        raise InputError(path, "the scan has no faces (a range scan must be a mesh)")
    if colours is None:
        raise InputError(path, "the scan has no vertex colours (needed to find the markers)")
    if faces.min() < 0 or faces.max() >= len(points):
        raise InputError(path, f"face indices out of range 0..{len(points) - 1}")
    repair = repair_faces(points, faces)
    if len(repair.faces) == 0:
        raise InputError(path, f"no faces left: all {len(faces)} are defective ({dropped_faces(repair.counts)})")
    used = np.unique(repair.faces)
    if len(used) < MIN_BODY_POINTS:
        raise InputError(path, f"only {len(used)} vertices are on usable faces (a body needs at least "
                               f"{MIN_BODY_POINTS})")
    size = float(np.ptp(points[used], axis=0).max()) * metres_per_unit
    lo, hi = BODY_SIZE_RANGE_M
    if size > 10 * hi or size < lo / 10:
        hint = "the scan looks like it is in millimetres or centimetres" if size > hi else "the scan looks too small"
        raise InputError(path, f"scan is {size:.3g} m across in the declared units '{units}'; {hint} "
                               f"(expected {lo}-{hi} m): fix 'units' in session.toml")
    return repair


def _ingest_one(job: IngestJob) -> dict:
    from pipeline.usd.scans import scan_stage

    source = read_scan_mesh(job.scan.file)
    repair = checked_scan(job.scan.file, source.points, source.faces, source.colours, job.metres_per_unit, job.units)
    like = stand_ins(source.points)  # a NaN vertex keeps its index, unreferenced, as a copy of a finite neighbour
    points, faces, colours = source.points[like], repair.faces, source.colours[like]
    metadata = {"name": job.scan.name, "dataset": job.scan.dataset, "source": job.scan.file.name,
                "sourceDigest": file_digest(job.scan.file), "units": job.units, **job.scanner}
    metadata["repairs"] = dict(repair.counts)
    if job.scan.date:
        metadata["date"] = job.scan.date
    stage = scan_stage(job.scan.name, points * job.metres_per_unit, faces, colours, metadata)
    save_stage_atomically(stage, job.layer, _provenance(job))
    return {"scan": job.scan.name, "points": len(points), "faces": len(faces), "repairs": dict(repair.counts)}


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
    repairs = {o.value["scan"]: o.value["repairs"] for o in outcomes}
    mended = repair_summary(list(repairs.values()))
    return StageReport(NAME, "ran" if todo else "skipped",
                       f"{len(todo)} scans written ({points} points), {skipped} up to date"
                       + (f"; {mended}" if mended else ""), details={"repairs": repairs} if repairs else None)
