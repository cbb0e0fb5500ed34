"""ingest (paper §2.1): each range scan of the session -> ``asset/scans/<scan>.usdc``.

Reads the PLY, OBJ or glTF as the scanner wrote it (vertex colours, or a texture sampled at the vertices), mends
and counts its defects, moves it from the scanner's frame and units into posable's (metres, Y up, facing +Z: the
transform fitted once per session to the reference scan's labels, :mod:`pipeline.core.subjectframe`), and writes a
``Mesh`` with its vertex colours. Scans are independent and map through the executor; a bad scan fails alone
(nothing is written for it) and the others still finish.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.asset import Provenance, file_digest, layer_is_current, save_stage_atomically
from pipeline.builder import StageContext, StageReport
from pipeline.core.meshrepair import MeshRepair, dropped_faces, repair_faces, repair_summary, stand_ins
from pipeline.core.subjectframe import SubjectFrame, describe
from pipeline.errors import InputError
from pipeline.executor import failures
from pipeline.formats.meshes import read_scan_mesh
from pipeline.session import ScanSpec, Session

NAME = "ingest"
BODY_SIZE_RANGE_M = (0.2, 4.0)
"""The largest extent of a scan of (part of) a person, metres; 100x off means wrong units."""
MIN_BODY_POINTS = 50
"""Fewer vertices on usable faces than this cannot be a scan of (part of) a person."""
PIECE_GAP_M = 0.05
"""A piece other than the body is dropped only when none of its vertices lies within this of the body's (and the
others hold under 10 % of the faces, :data:`pipeline.core.meshrepair.SMALL_PIECE_FRACTION`): a turntable or a stool,
not a fragment of the body beside a hole (the virtual scans' lie 21-25 mm off)."""


@dataclass(frozen=True)
class IngestJob:
    scan: ScanSpec
    layer: Path
    units: str
    metres_per_unit: float
    scanner: dict
    frame: tuple[float, ...] | None = None
    """The scanner-to-posable matrix, row-major ``(16,)`` (:func:`scanner_frame`); None: only the units."""
    palette: tuple[tuple[int, int, int], ...] = ()
    """The markerset's colours: a piece with a sample near one (a marker dot) is never dropped."""


def marker_coloured(colours: np.ndarray, palette) -> np.ndarray:
    """``(N,) bool``: samples within :data:`pipeline.core.markerfind.MAX_COLOUR_DISTANCE` of a palette colour, as
    the marker stage's candidates are (:func:`pipeline.core.markerfind.classify_samples`), without its contrast
    test: a superset of every dot's samples."""
    from pipeline.core.markerfind import MAX_COLOUR_DISTANCE

    out = np.zeros(len(colours), dtype=bool)
    c = np.asarray(colours, dtype=np.float64)
    for rgb in palette:
        out |= np.linalg.norm(c - np.asarray(rgb, dtype=np.float64), axis=1) <= MAX_COLOUR_DISTANCE
    return out


def checked_scan(path: Path, points: np.ndarray, faces: np.ndarray, colours: np.ndarray | None,
                 metres_per_unit: float, units: str, palette=()) -> MeshRepair:
    """The scan's defects mended (:func:`pipeline.core.meshrepair.repair_faces`: the faces kept and a count per
    defect; pieces other than the body dropped when small and :data:`PIECE_GAP_M` off it, never one with a sample
    of a ``palette`` colour); raise an InputError naming ``path`` if what is left cannot be a body (see
    docs/file-formats.md)."""
    if len(points) == 0:
        raise InputError(path, "the scan has no vertices")
    if len(faces) == 0:
        raise InputError(path, "the scan has no faces (a range scan must be a mesh)")
    if colours is None:
        raise InputError(path, "the scan has no vertex colours (needed to find the markers)")
    if faces.min() < 0 or faces.max() >= len(points):
        raise InputError(path, f"face indices out of range 0..{len(points) - 1}")
    must_keep = np.flatnonzero(marker_coloured(colours, palette))
    repair = repair_faces(points, faces, keep_largest_piece=True, must_keep=must_keep,
                          far=PIECE_GAP_M / metres_per_unit)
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
    repair = checked_scan(job.scan.file, source.points, source.faces, source.colours, job.metres_per_unit, job.units,
                          job.palette)
    like = stand_ins(source.points)  # a NaN vertex keeps its index, unreferenced, as a copy of a finite neighbour
    points, faces, colours = source.points[like], repair.faces, source.colours[like]
    metadata = {"name": job.scan.name, "dataset": job.scan.dataset, "source": job.scan.file.name,
                "sourceDigest": file_digest(job.scan.file), "units": job.units, **job.scanner}
    metadata["repairs"] = dict(repair.counts)
    if job.scan.date:
        metadata["date"] = job.scan.date
    metadata["scannerToPosable"] = [float(v) for v in _matrix(job).ravel()]
    metadata["sizeInUnits"] = float(np.ptp(points[np.unique(faces)], axis=0).max())  # the body's: no turntable
    metadata["edgeInUnits"] = float(np.median(np.linalg.norm(points[faces[:, [1, 2, 0]]] - points[faces], axis=2)))
    if job.frame is None:  # posable's frame already: only the units, today's points bit for bit
        stage = scan_stage(job.scan.name, points * job.metres_per_unit, faces, colours, metadata)
    else:
        matrix = _matrix(job)
        stage = scan_stage(job.scan.name, points @ matrix[:3, :3].T + matrix[:3, 3], faces, colours, metadata)
    save_stage_atomically(stage, job.layer, _provenance(job))
    return {"scan": job.scan.name, "points": len(points), "faces": len(faces), "repairs": dict(repair.counts)}


def _matrix(job: IngestJob) -> np.ndarray:
    """The job's scanner-to-posable ``(4, 4)`` matrix: scanner units in, metres out."""
    if job.frame is None:
        return np.diag([job.metres_per_unit] * 3 + [1.0])
    return np.array(job.frame, dtype=np.float64).reshape(4, 4)


def _provenance(job: IngestJob) -> Provenance:
    config = {"units": job.units, "scanner": job.scanner, "dataset": job.scan.dataset, "date": job.scan.date}
    if job.frame is not None:  # absent in posable's frame, so those stamps stay as they were
        config["scannerToPosable"] = list(job.frame)
    return Provenance(NAME, config, {job.scan.file.name: file_digest(job.scan.file)})


def run(context: StageContext) -> StageReport:
    session = context.session
    scanner = {"scanner": session.scanner.model, "pitchHorizontalMm": session.scanner.pitch_horizontal_mm,
               "pitchVerticalMm": session.scanner.pitch_vertical_mm}
    found, posables = scanner_frame(session)
    frame = None if posables else tuple(float(v) for v in found.matrix.ravel())
    palette = tuple(tuple(int(c) for c in rgb) for rgb in session.markerset.colours.values())
    jobs = [IngestJob(scan, context.layout.scan_layer(scan.name), session.units, session.metres_per_unit, scanner,
                      frame, palette) for scan in session.scans]
    todo = [job for job in jobs if not layer_is_current(job.layer, _provenance(job))]
    outcomes = context.executor.map(_ingest_one, todo, label=f"ingest {len(todo)} scans")
    if errors := failures(outcomes):
        more = f" ({len(errors) - 1} more scans failed)" if len(errors) > 1 else ""
        raise InputError(errors[0].where, errors[0].what + more)
    check_sizes(session, {job.scan.name: _recorded_size(job.layer) for job in jobs},
                {job.scan.name: _recorded_size(job.layer, "edgeInUnits") for job in jobs})
    skipped = len(jobs) - len(todo)
    points = sum(o.value["points"] for o in outcomes)
    repairs = {o.value["scan"]: o.value["repairs"] for o in outcomes}
    mended = repair_summary(list(repairs.values()))
    return StageReport(NAME, "ran" if todo else "skipped",
                       f"{len(todo)} scans written ({points} points), {skipped} up to date; "
                       f"frame: {frame_summary(found, posables, session)}"
                       + (f"; {mended}" if mended else ""), details={"repairs": repairs} if repairs else None)


FRAME_SNAP_DEGREES = 2.0
FRAME_SNAP_METRES = 0.2
"""A fitted frame within these of posable's is posable's: only the units are converted (today's points, bit for
bit), unless the session names ``up`` or ``front``. The rotation is good to a few hundredths of a degree, but the
translation carries the markers' offset from their joints and the subject's proportions against the template's:
the virtual subject, which stands where the template does, fits 12 cm off (its markers sit 6-24 cm above their
joints' template positions). The solve places the skeleton at the markers wherever they are (paper §3.3)."""


def template_joint_positions() -> dict[str, np.ndarray]:
    """Each joint's rest position ``(3,)`` metres in posable's frame: the skeleton template's bone translations
    chained from the base at the origin, every rotation zero (:func:`pipeline.core.kinematics.rest_origins`)."""
    from pipeline.core import kinematics as kin
    from pipeline.specs.skeleton import load_skeleton

    model = kin.kinematic_model(load_skeleton())
    glob = kin.global_vector(model, kin.Kinematics(model.default_translations, model.default_axes))
    return dict(zip(model.names, kin.rest_origins(model, glob), strict=True))


def scanner_frame(session: Session) -> tuple[SubjectFrame, bool]:
    """The transform from the session's scanner frame to posable's (:mod:`pipeline.core.subjectframe`), fitted to
    the reference scan's hand labels, and whether only the units are converted: the fit was within
    :data:`FRAME_SNAP_DEGREES` and :data:`FRAME_SNAP_METRES` of posable's frame, or there are no reference labels
    on three joints to fit (today's behaviour). An InputError names the reference scan's labels when their scale
    disagrees with the declared units."""
    from pipeline.core import subjectframe as sf

    frame = fitted_frame(session)
    given = session.up is not None or session.front is not None
    if frame is None or (not given and sf.within(frame, FRAME_SNAP_DEGREES, FRAME_SNAP_METRES)):
        return sf.units_only(session.metres_per_unit), True
    return frame, False


def fitted_frame(session: Session) -> SubjectFrame | None:
    """The fit of :func:`scanner_frame` before any snapping; None without reference labels on three joints."""
    from pipeline.core import subjectframe as sf
    from pipeline.session import UNITS_TO_METRES, read_labels

    reference = session.scan(session.reference_scan)
    mpu = session.metres_per_unit
    if reference.labels is None:
        return None
    labels = read_labels(reference.labels, session.markerset)
    joints = template_joint_positions()
    joint_of = {m.label: m.joint for m in session.markerset.markers}
    names = sorted(labels)
    index = {name: i for i, name in enumerate(names)}
    pairs = np.array([(index[a], index[b]) for a, b in session.markerset.mirror_pairs if a in index and b in index],
                     dtype=np.int64).reshape(-1, 2)
    joint_names = sorted({joint_of[n] for n in names})
    if len(joint_names) < 3:
        return None
    try:
        frame = sf.fit_subject_frame(np.array([labels[n] for n in names]).reshape(-1, 3),
                                     np.array([joints[joint_of[n]] for n in names]).reshape(-1, 3),
                                     np.array([joint_names.index(joint_of[n]) for n in names], dtype=np.int64),
                                     pairs, mpu, session.up, session.front)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise InputError(reference.labels, f"the reference scan's labels do not fix the scanner's frame ({exc}); "
                                           "label markers on at least three joints") from None
    if problem := sf.units_problem(frame.marker_scale, mpu, UNITS_TO_METRES):
        raise InputError(reference.labels, f"reference scan '{reference.name}': {problem}, not '{session.units}' "
                                           "as session.toml says: fix 'units'")
    return frame


SIZE_SLIPS = (10.0, 2.54, 25.4, 100.0, 1000.0)
SIZE_TOLERANCE = 1.6
"""A scan may be this many times larger or smaller than the reference scan (another pose, part of the body), and
its median edge (the scanner's pitch) as many times longer or shorter; the nearest unit slip, 2.54x, lies beyond."""


def _recorded_size(layer: Path, key: str = "sizeInUnits") -> float | None:
    """The scan's largest extent (or ``edgeInUnits``, its median edge) in the session's units, as ingest recorded it
    (None: an older layer)."""
    from pipeline.usd.scans import read_scan_metadata

    value = read_scan_metadata(layer).get(key)
    return float(value) if value is not None else None


def check_sizes(session: Session, sizes: dict[str, float | None], edges: dict[str, float | None] | None = None) -> None:
    """Refuse a scan whose size (its largest extent, in the declared units) disagrees with the reference scan's by
    about a unit slip (10x, 2.54x, ...), naming the scan and the units it looks like it is in. With ``edges`` (each
    scan's median edge), only when its pitch disagrees the same way too: a scan of part of the body is smaller, but
    the same scanner samples it at the same pitch."""
    from pipeline.session import UNITS_TO_METRES

    ref = sizes.get(session.reference_scan)
    if not ref:
        return
    for scan in session.scans:
        size = sizes.get(scan.name)
        if not size or scan.name == session.reference_scan:
            continue
        ratio = size / ref
        if 1.0 / SIZE_TOLERANCE <= ratio <= SIZE_TOLERANCE:
            continue
        edge, ref_edge = (edges or {}).get(scan.name), (edges or {}).get(session.reference_scan)
        if edge and ref_edge and (1.0 / SIZE_TOLERANCE <= edge / ref_edge <= SIZE_TOLERANCE
                                  or (edge > ref_edge) != (ratio > 1.0)):
            continue
        factor = min(SIZE_SLIPS, key=lambda f: abs(np.log(max(ratio, 1.0 / ratio) / f)))
        mpu = session.metres_per_unit / ratio
        likely = min(UNITS_TO_METRES, key=lambda u: abs(np.log(mpu / UNITS_TO_METRES[u])))
        raise InputError(scan.file, f"scan '{scan.name}' is about {factor:g}x {'larger' if ratio > 1 else 'smaller'}"
                                    f" than the reference scan '{session.reference_scan}' ({size:.4g} against "
                                    f"{ref:.4g} {session.units} across): it looks like it is in '{likely}', not "
                                    f"'{session.units}' (all scans of a session share its units); fix its export")


def frame_summary(frame: SubjectFrame, posables: bool, session: Session) -> str:
    """The ingest summary's words on the frame: "posable's (fit within 0.03 deg, 123 mm), m" or what was found."""
    if not posables:
        return describe(frame, session.units)
    fitted = fitted_frame(session)
    if fitted is None:
        return f"as given, {session.units} (no reference labels on three joints to fit)"
    return f"posable's (fit within {fitted.angle_deg:.2g} deg, {fitted.offset_m * 1000:.0f} mm), {session.units}"
