"""markers (paper §2.3): find the marker dots on every scan and label them automatically.

The reference scan's dots are labelled from the hand labels a person clicked once
(``labels/<reference>.csv``); every other scan is labelled by :mod:`pipeline.core.labelling`
from those reference positions, without a person. Then the session labels itself further, in
rounds: where each segment hinges on its parent is estimated from the scans that verify both
(:func:`~pipeline.core.labelling.estimate_joints`), markers the reference scan did not see get
reference positions from the scans whose labels name them
(:func:`~pipeline.core.labelling.learn_reference`), and every scan is labelled again with both.
A person can correct any scan by giving it a ``labels`` file in ``session.toml``; those labels
win. Each scan's markers go to ``scans/<scan>.markers.usda`` (which sublayers the scan), as
``PosableMarker`` prims.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.asset import Provenance, file_digest, layer_is_current, save_stage_atomically
from pipeline.builder import StageContext, StageReport
from pipeline.core.labelling import (
    ScanLabels,
    estimate_joints,
    label_dots,
    label_unreferenced,
    learn_reference,
)
from pipeline.core.markerfind import Dots, find_dots
from pipeline.errors import InputError
from pipeline.executor import failures
from pipeline.session import MarkerSet, ScanSpec, Session, read_labels
from pipeline.specs.templates import load_joint_graph

NAME = "markers"
HAND_LABEL_RADII = 2.0
"""A hand label names the dot of its colour within this many dot radii of the click."""
LEARN_ROUNDS = 3
"""Most rounds of relabelling every scan with the joints and the reference positions learned so far
(each round after the first only where the one before learned a marker)."""


@dataclass(frozen=True)
class MarkerModel:
    """The marker set as arrays, plus the segment tree the labeller walks (picklable)."""

    labels: tuple[str, ...]
    joints: tuple[str, ...]
    colour_names: tuple[str, ...]
    palette: np.ndarray  # (K, 3) 0-255
    colour: np.ndarray  # (M,) palette index
    segment: np.ndarray  # (M,) segment index
    segment_parent: np.ndarray  # (G,) nearest ancestor segment with markers, -1 at a root
    sets: tuple[tuple[str, ...], ...]
    dot_radius: float  # metres

    @classmethod
    def from_markerset(cls, markerset: MarkerSet) -> MarkerModel:
        joints = load_joint_graph()
        by_name = {j.name: j for j in joints}
        used = [j.name for j in joints if any(m.joint == j.name for m in markerset.markers)]

        def carrier(name: str) -> int:
            parent = by_name[name].parent
            while parent is not None and parent not in used:
                parent = by_name[parent].parent
            return used.index(parent) if parent is not None else -1

        names = tuple(markerset.colours)
        return cls(
            labels=markerset.labels, joints=tuple(m.joint for m in markerset.markers), colour_names=names,
            palette=np.array([markerset.colours[c] for c in names], dtype=np.float64),
            colour=np.array([names.index(m.colour) for m in markerset.markers], dtype=np.int64),
            segment=np.array([used.index(m.joint) for m in markerset.markers], dtype=np.int64),
            segment_parent=np.array([carrier(n) for n in used], dtype=np.int64),
            sets=tuple(m.sets for m in markerset.markers), dot_radius=markerset.dot_radius,
        )

    def painted(self, dataset: str) -> np.ndarray:
        return np.array([dataset == "reference" or dataset in s for s in self.sets])


@dataclass(frozen=True)
class MarkersJob:
    scan: ScanSpec
    scan_layer: Path
    model: MarkerModel
    reference: np.ndarray | None  # (M, 3) metres, NaN where unseen; None for the reference scan itself


@dataclass(frozen=True)
class Found:
    """One scan's dots and their automatic labels (before the cross-scan pass and hand labels)."""

    scan: ScanSpec
    dots: Dots
    labels: ScanLabels | None  # None for the reference scan


def _find(scan_layer: Path, model: MarkerModel) -> Dots:
    from pipeline.usd.scans import read_scan_layer

    points, faces, colours, _ = read_scan_layer(scan_layer)
    return find_dots(points, faces, colours, model.palette, model.dot_radius)


def hand_labelled(dots: Dots, hand: dict[str, np.ndarray],
                  model: MarkerModel) -> tuple[dict[int, int], dict[int, np.ndarray]]:
    """Match hand labels to dots.

    Returns ``({dot index: marker index}, {marker index: click})``: a click on a dot of the
    marker's colour (within two dot radii) names that dot; a click where the finder found no such
    dot (a dot it rejected, e.g. cut by a hole) stands for the marker itself, at the click.
    """
    on_dots: dict[int, int] = {}
    clicks: dict[int, np.ndarray] = {}
    for label, click in sorted(hand.items()):
        m = model.labels.index(label)
        distance = np.linalg.norm(dots.positions - click, axis=1) if len(dots) else np.zeros(0)
        distance = np.where(dots.colour == model.colour[m], distance, np.inf)
        if len(distance) and distance.min() <= HAND_LABEL_RADII * model.dot_radius:
            on_dots[int(np.argmin(distance))] = m
        else:
            clicks[m] = np.asarray(click, dtype=np.float64)
    return on_dots, clicks


def reference_positions(dots: Dots, hand: dict[str, np.ndarray], model: MarkerModel) -> np.ndarray:
    """``(M, 3)`` marker positions on the reference scan (metres), NaN for unlabelled markers."""
    reference = np.full((len(model.labels), 3), np.nan)
    on_dots, clicks = hand_labelled(dots, hand, model)
    for d, m in on_dots.items():
        reference[m] = dots.positions[d]
    for m, click in clicks.items():
        reference[m] = click
    return reference


def _detect(job: MarkersJob) -> Found:
    """Find the dots of one scan and label them from the reference (executor work item)."""
    model = job.model
    dots = _find(job.scan_layer, model)
    if job.reference is None:
        return Found(job.scan, dots, None)
    painted = model.painted(job.scan.dataset)
    result = label_dots(job.reference, model.colour, model.segment, model.segment_parent, painted,
                        dots.positions, dots.colour, _rng(job.scan))
    labels = ScanLabels(dots.positions, dots.colour, painted, result)
    return Found(job.scan, dots, labels)


@dataclass(frozen=True)
class RelabelJob:
    scan: ScanSpec
    labels: ScanLabels  # its dots, their colours and painted markers (the earlier result is replaced)
    model: MarkerModel
    reference: np.ndarray  # (M, 3) metres, NaN where still unknown
    joints: np.ndarray  # (G, 3) metres, NaN where unknown


def _rng(scan: ScanSpec) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(scan.name.encode()))


def _relabel(job: RelabelJob) -> ScanLabels:
    """Label one scan's dots again, from the learned reference positions and joints (executor work item)."""
    model, labels = job.model, job.labels
    result = label_dots(job.reference, model.colour, model.segment, model.segment_parent, labels.painted,
                        labels.dots, labels.dot_colour, _rng(job.scan), joints=job.joints)
    return ScanLabels(labels.dots, labels.dot_colour, labels.painted, result)


def relabel_session(context: StageContext, model: MarkerModel, reference: np.ndarray, specs: list[ScanSpec],
                    scans: list[ScanLabels]) -> tuple[list[ScanLabels], np.ndarray]:
    """The session's labels after the learning rounds (:data:`LEARN_ROUNDS`), and the reference
    positions they were labelled from (the reference scan's, plus those learned)."""
    known = reference
    for round_ in range(LEARN_ROUNDS):
        joints = estimate_joints(known, model.segment, model.segment_parent, [s.result for s in scans])
        named = label_unreferenced(known, model.colour, model.segment, model.segment_parent, scans)
        learned = learn_reference(known, model.segment, scans, named)
        if round_ and np.isfinite(learned).all(axis=1).sum() == np.isfinite(known).all(axis=1).sum():
            break
        known = learned
        jobs = [RelabelJob(spec, s, model, known, joints) for spec, s in zip(specs, scans, strict=True)]
        outcomes = context.executor.map(_relabel, jobs, label=f"labelling {len(jobs)} scans again")
        if errors := failures(outcomes):
            raise InputError(errors[0].where, errors[0].what)
        scans = [o.value for o in outcomes]
    return scans, known


def _records(found: Found, marker: np.ndarray, doubtful: np.ndarray, confidence: np.ndarray, source: np.ndarray,
             model: MarkerModel) -> list:
    from pipeline.usd.markers import MarkerRecord

    dots = found.dots
    records = []
    for d in range(len(dots)):
        m = int(marker[d])
        status = "unlabelled" if m < 0 else "doubtful" if doubtful[d] else "labelled"
        records.append(MarkerRecord(
            label=model.labels[m] if m >= 0 else "", colour=model.colour_names[dots.colour[d]],
            rgb=tuple(float(c) for c in dots.rgb[d]), joint=model.joints[m] if m >= 0 else "",
            position=tuple(float(c) for c in dots.positions[d]), confidence=round(float(confidence[d]), 4),
            status=status, source=str(source[d]) if m >= 0 else "none", samples=int(dots.samples[d])))
    return records


def _click_records(clicks: dict[int, np.ndarray], model: MarkerModel) -> list:
    """Markers a person labelled where the finder found no dot: at the click, trusted, 0 samples."""
    from pipeline.usd.markers import MarkerRecord

    return [MarkerRecord(label=model.labels[m], colour=model.colour_names[model.colour[m]],
                         rgb=tuple(float(c) for c in model.palette[model.colour[m]]), joint=model.joints[m],
                         position=tuple(float(c) for c in click), confidence=1.0, status="labelled", source="hand",
                         samples=0) for m, click in sorted(clicks.items())]


def _hand_labels(session: Session, scan: ScanSpec, to_posable: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """A scan's hand labels in posable's frame, metres: through ``to_posable (4, 4)``, the transform ingest applied
    to the scans (None: only the units)."""
    if scan.labels is None:
        return {}
    labels = read_labels(scan.labels, session.markerset)
    if to_posable is None:
        return {k: v * session.metres_per_unit for k, v in labels.items()}
    return {k: to_posable[:3, :3] @ v + to_posable[:3, 3] for k, v in labels.items()}


def _scanner_to_posable(layer: Path) -> np.ndarray | None:
    """The scanner-to-posable matrix ingest recorded in a scan layer, None when it is only the units."""
    from pipeline.usd.scans import read_scan_metadata

    recorded = read_scan_metadata(layer).get("scannerToPosable")
    if recorded is None:
        return None
    matrix = np.array(list(recorded), dtype=np.float64).reshape(4, 4)
    scale = matrix[0, 0]
    return None if np.array_equal(matrix, np.diag([scale, scale, scale, 1.0])) else matrix


def run(context: StageContext) -> StageReport:
    from pipeline.usd.markers import markers_stage

    session, layout = context.session, context.layout
    model = MarkerModel.from_markerset(session.markerset)
    ref_spec = session.scan(session.reference_scan)
    if ref_spec.labels is None:
        raise InputError(session.root / "session.toml",
                         f"the reference scan '{ref_spec.name}' needs hand labels (a 'labels' file)")
    for scan in session.scans:
        if not layout.scan_layer(scan.name).is_file():
            raise InputError(layout.scan_layer(scan.name), "missing: run the ingest stage first")
    # Labels of one scan depend on every scan (the cross-scan pass), so every layer's stamp covers all inputs.
    inputs = {"markerset": file_digest(session.markerset.path)}
    for scan in session.scans:
        inputs[f"scans/{scan.name}"] = file_digest(layout.scan_layer(scan.name))
        if scan.labels:
            inputs[f"labels/{scan.name}"] = file_digest(scan.labels)
    # The learning rounds are part of the config: layers labelled without them are not up to date.
    prov = Provenance(NAME, {"reference": ref_spec.name, "datasets": {s.name: s.dataset for s in session.scans},
                             "learn_rounds": LEARN_ROUNDS}, inputs)
    if all(layer_is_current(layout.markers_layer(s.name), prov) for s in session.scans):
        return StageReport(NAME, "skipped", f"{len(session.scans)} scans up to date")

    # The reference scan first (its hand labels are what every other scan is labelled from), once.
    ref_found = _detect(MarkersJob(ref_spec, layout.scan_layer(ref_spec.name), model, None))
    to_posable = _scanner_to_posable(layout.scan_layer(ref_spec.name))
    reference = reference_positions(ref_found.dots, _hand_labels(session, ref_spec, to_posable), model)
    others = [s for s in session.scans if s.name != ref_spec.name]
    jobs = [MarkersJob(s, layout.scan_layer(s.name), model, reference) for s in others]
    outcomes = context.executor.map(_detect, jobs, label=f"markers on {len(jobs)} scans")
    if errors := failures(outcomes):
        more = f" ({len(errors) - 1} more scans failed)" if len(errors) > 1 else ""
        raise InputError(errors[0].where, errors[0].what + more)
    by_name = {ref_spec.name: ref_found, **{o.item.scan.name: o.value for o in outcomes}}
    found: list[Found] = [by_name[s.name] for s in session.scans]
    labelled_scans = [f for f in found if f.labels is not None]
    final, known = relabel_session(context, model, reference, [f.scan for f in labelled_scans],
                                   [f.labels for f in labelled_scans])
    relabelled = label_unreferenced(known, model.colour, model.segment, model.segment_parent, final)
    new_marker = {f.scan.name: (m, s.result.doubtful) for f, m, s in zip(labelled_scans, relabelled, final,
                                                                         strict=True)}

    rows = []
    palette = {name: tuple(int(c) for c in rgb) for name, rgb in zip(model.colour_names, model.palette, strict=True)}
    for f in found:
        n = len(f.dots)
        marker, doubtful = np.full(n, -1), np.zeros(n, dtype=bool)
        confidence, source = f.dots.confidence.copy(), np.array(["auto"] * n, dtype=object)
        if f.labels is not None:
            marker, doubtful = (a.copy() for a in new_marker[f.scan.name])
        hand = _hand_labels(session, f.scan, to_posable)
        clicks: dict[int, np.ndarray] = {}
        if hand:  # a person's labels win: they replace whatever the labeller said
            on_dots, clicks = hand_labelled(f.dots, hand, model)
            for d, m in on_dots.items():
                marker[marker == m] = -1
                marker[d], doubtful[d], confidence[d], source[d] = m, False, 1.0, "hand"
            for m in clicks:
                marker[marker == m] = -1
        records = _records(f, marker, doubtful, confidence, source, model) + _click_records(clicks, model)
        stage = markers_stage(f.scan.name, layout.scan_layer(f.scan.name).name, records, model.dot_radius, palette,
                              {"stage": NAME, "version": __version__, "digest": prov.digest()})
        save_stage_atomically(stage, layout.markers_layer(f.scan.name), prov)
        status = [r.status for r in records]
        rows.append({"scan": f.scan.name, "found": n, "labelled": status.count("labelled"),
                     "doubtful": status.count("doubtful")})
    labelled = sum(r["labelled"] for r in rows)
    doubtful = sum(r["doubtful"] for r in rows)
    return StageReport(NAME, "ran", f"{len(rows)} scans: {sum(r['found'] for r in rows)} dots, {labelled} labelled, "
                                    f"{doubtful} doubtful", details={"scans": rows})
