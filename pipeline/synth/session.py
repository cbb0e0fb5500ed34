"""``posable synth``: a virtual scanning session, handed over as a studio would, plus ground truth.

Writes into ``SESSION/``::

    session.toml     scanner, units, the scans and their data sets, named poses
    markerset.toml   label, colour and joint of every marker
    scans/*.ply      one binary PLY with vertex colours per scan (all four views); with ``--export studio`` a
                     textured OBJ (+ MTL + PNG) in the studio scanner's frame, standing on a turntable
    labels/reference.csv   the dots a person would click once, on the reference scan
    motion/<take>.bvh, .trc  a few seconds of upper-body motion (:mod:`pipeline.synth.motion`)
    truth/           never read by the pipeline, only by ``posable evaluate`` (docs/file-formats.md)

The same preset, seed and morph give the same bytes.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from pipeline import __version__
from pipeline.asset import checked_output_folder, write_text_atomically
from pipeline.core.markerfind import boundary_vertices
from pipeline.errors import InputError
from pipeline.executor import Executor, SerialExecutor, failures
from pipeline.formats.arrays import write_npz
from pipeline.formats.ply import write_ply
from pipeline.session import SESSION_FILE
from pipeline.specs.poses import POSE_PARAMETERS
from pipeline.synth import posing
from pipeline.synth.markerplan import MARKER_COLOURS, MarkerPlacement, place_markers
from pipeline.synth.motion import write_take
from pipeline.synth.poseplan import SESSION_POSES, PlannedScan, heldout_poses, scan_plan
from pipeline.synth.presets import DEFAULT_PRESET, FRAMES, PRESETS, Preset
from pipeline.synth.scanner import ScannerConfig, scan
from pipeline.synth.subject import Subject, load_subject
from pipeline.synth.textured import turntable, write_textured_obj

TRUTH_FORMAT = 1
STUDIO_TURN_DEG = 35.0
STUDIO_OFFSET_M = (0.5, -1.0, 1.0)
"""The studio's scanner: Z up, millimetres, the subject turned 35 degrees about the vertical and its hips at this
point of the scanner's frame, metres (1.5 m off the origin, 1 m above its floor)."""


def studio_transform() -> np.ndarray:
    """``(4, 4)``: posable's frame (metres) -> the studio scanner's (millimetres, Z up), column vectors."""
    turn = np.radians(STUDIO_TURN_DEG)
    c, s = np.cos(turn), np.sin(turn)
    about_up = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about posable's +Y
    y_up_to_z_up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    out = np.eye(4)
    out[:3, :3] = 1000.0 * y_up_to_z_up @ about_up
    out[:3, 3] = 1000.0 * np.array(STUDIO_OFFSET_M)
    return out


def _exported(points: np.ndarray, frame: str) -> np.ndarray:
    """``points (N, 3)`` metres in posable's frame, as ``frame`` writes them (unchanged for posable's)."""
    if frame == "posable":
        return points
    matrix = studio_transform()
    return points @ matrix[:3, :3].T + matrix[:3, 3]


NOISE_SIGMA = 0.0005
CLICKABLE_SAMPLES = 3
"""A dot with this many samples (in any view, whole or cut) is one a person labels by hand."""
VISIBLE_FRACTION = 0.5
"""A marker counts as visible when one view recorded at least this share of its dot's samples,
none of them on the edge of that view's range data (a dot cut by a hole is not wholly seen)."""


def scanned_height_range(subject: Subject) -> tuple[float, float]:
    """The upper body, hips to the top of the head: (y_min, y_max) metres in the neutral pose."""
    neutral = posing.posed_points(subject, {})
    hips = subject.bone_heads[subject.bone_names.index("spine05"), 1]
    return float(hips - 0.05), float(neutral[:, 1].max() + 0.01)


@dataclass(frozen=True)
class ScanJob:
    """Everything one worker needs to scan one pose (picklable)."""

    root: Path
    index: int
    plan: PlannedScan
    morph: dict[str, float]
    seed: int
    config: ScannerConfig
    placement: MarkerPlacement
    painted: np.ndarray = field(repr=False)
    frame: str = "posable"


def _expected_dot_samples(config: ScannerConfig) -> float:
    return np.pi * config.dot_radius**2 / (config.pitch_horizontal * config.pitch_vertical)


def reference_visibility(subject: Subject, pose: dict[str, float], config: ScannerConfig,
                         seed: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A test of which skin points the scanner sees whole in the pose of the reference scan, as a studio checks
    where its markers will show: ``seen(triangle (C,), barycentric (C, 3)) -> (C,) bool``, true where one head
    records at least :data:`VISIBLE_FRACTION` of the samples a dot there would get, none on the edge of its range
    data (the criterion of ``truth/scans/*.npz`` ``marker_visible``). Scans the bare subject once, with its own
    random generator (the session's is left as it was)."""
    from scipy.spatial import cKDTree

    points = posing.posed_points(subject, pose)
    probe = scan(points, subject.triangles, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8), config,
                 np.random.default_rng([seed, 0x766973]))  # "vis"
    edge = boundary_vertices(probe.faces, len(probe.points))
    views = [np.flatnonzero(probe.view == v) for v in range(config.heads)]
    trees = [cKDTree(probe.points[rows]) for rows in views]
    need = VISIBLE_FRACTION * _expected_dot_samples(config)

    def seen(triangle: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
        at = np.einsum("ck,ckd->cd", barycentric, points[subject.triangles[triangle]])
        out = np.zeros(len(at), dtype=bool)
        for rows, tree in zip(views, trees, strict=True):
            for c, near in enumerate(tree.query_ball_point(at, config.dot_radius)):
                out[c] |= len(near) >= need and not edge[rows[near]].any()
        return out

    return seen


def _scan_one(job: ScanJob) -> dict[str, Any]:
    """Pose the subject, scan it, write the PLY and the scan's truth; returns a summary."""
    subject = load_subject(job.morph)
    points = posing.posed_points(subject, job.plan.pose)
    markers = job.placement.positions(points, subject.triangles)
    colours = np.array([MARKER_COLOURS[c] for c in job.placement.colours], dtype=np.uint8)
    painted = np.flatnonzero(job.painted)
    rng = np.random.default_rng([job.seed, job.index])
    result = scan(points, subject.triangles, markers[painted], colours[painted], job.config, rng)

    comments = (f"posable {__version__} virtual scanner", f"scan {job.plan.name}", f"dataset {job.plan.dataset}",
                f"pitch_mm {job.config.pitch_horizontal * 1000:g} {job.config.pitch_vertical * 1000:g}",
                "units m" if job.frame == "posable" else "units mm")
    if job.frame == "posable":
        write_ply(job.root / "scans" / f"{job.plan.name}.ply", result.points, result.faces, result.colours, comments)
    else:  # as a studio hands it over: textured OBJ, the turntable under the subject, in the scanner's frame
        table_points, table_faces, table_colours = turntable(result.points)
        write_textured_obj(job.root / "scans" / f"{job.plan.name}.obj",
                           _exported(np.vstack([result.points, table_points]), job.frame),
                           np.vstack([result.faces, table_faces + len(result.points)]),
                           np.vstack([result.colours, table_colours]), comments=(*comments, "turntable last"))

    # Visibility and the clicked position of each painted dot, from the samples within its radius.
    counts = np.zeros(len(markers), dtype=np.int64)
    clicked = np.full((len(markers), 3), np.nan)
    clickable = np.zeros(len(markers), dtype=bool)
    edge = boundary_vertices(result.faces, len(result.points))
    for m in painted:
        near = np.flatnonzero(np.linalg.norm(result.points - markers[m], axis=1) <= job.config.dot_radius)
        if len(near):
            whole = [v for v in np.unique(result.view[near]) if not edge[near[result.view[near] == v]].any()]
            counts[m] = max((int((result.view[near] == v).sum()) for v in whole), default=0)
            clicked[m] = result.points[near].mean(axis=0)
            clickable[m] = len(near) >= CLICKABLE_SAMPLES
    visible = counts >= VISIBLE_FRACTION * _expected_dot_samples(job.config)

    joints = posing.joint_centres(subject, job.plan.pose)
    write_npz(job.root / "truth" / "scans" / f"{job.plan.name}.npz", {
        "surface": points.astype(np.float32),
        "joint_centres": np.array([joints[n] for n in sorted(joints)]),
        "markers": markers,
        "marker_painted": job.painted,
        "marker_visible": visible,
        "marker_samples": counts,
    })
    return {"name": job.plan.name, "points": len(result.points), "faces": len(result.faces),
            "painted": len(painted), "visible": int(visible.sum()), "clicked": clicked, "clickable": clickable,
            "joint_names": sorted(joints)}


def is_virtual_session(folder: str | os.PathLike[str]) -> bool:
    """True for a folder ``posable synth`` wrote: its ``session.toml`` records the synth run (a ``[synth]`` table
    with the ``posable`` version), whatever the folder is called."""
    path = Path(folder) / SESSION_FILE
    try:
        record = tomllib.loads(path.read_text(encoding="utf-8")).get("synth")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    return isinstance(record, dict) and isinstance(record.get("posable"), str)


def synthesize(root: str | os.PathLike[str], preset: str = DEFAULT_PRESET, seed: int = 0,
               morph: dict[str, float] | None = None, executor: Executor | None = None,
               only: tuple[str, ...] | None = None, force: bool = False, frame: str = "posable") -> dict[str, Any]:
    """Write a complete virtual session into ``root``; returns a summary (sizes, marker counts).

    ``preset`` is ``"quick"`` or ``"paper"``; ``morph`` the subject's body shape
    (:func:`pipeline.synth.subject.parse_morph`). ``only`` restricts the scans to those names
    (the reference scan is always kept): a small session for tests. ``root`` must be new, empty or a virtual
    session (:func:`is_virtual_session`), whose files are replaced; anything else is someone's work and is refused
    unless ``force``. ``frame``: :data:`FRAMES`, ``"studio"`` writes the scans, the hand labels and
    ``units = "mm"`` as a studio's scanner would (:func:`studio_transform`), each scan a textured OBJ with a
    turntable under the subject (:mod:`pipeline.synth.textured`); the truth stays in posable's frame.
    """
    if frame not in FRAMES:
        raise InputError("--export", f"unknown frame '{frame}' (known: {', '.join(FRAMES)})")
    if preset not in PRESETS:
        raise InputError("--preset", f"unknown preset '{preset}' (known: {', '.join(PRESETS)})")
    spec = PRESETS[preset]
    out = checked_output_folder(root, is_virtual_session, "a virtual session of posable synth", force)
    executor = executor or SerialExecutor()
    subject = load_subject(morph or {})
    rng = np.random.default_rng(seed)
    y_min, y_max = scanned_height_range(subject)
    config = ScannerConfig(y_min=y_min, y_max=y_max, pitch_horizontal=spec.pitch_horizontal,
                           pitch_vertical=spec.pitch_vertical, noise_sigma=NOISE_SIGMA, dot_radius=spec.dot_radius)
    full_plan = scan_plan(preset)
    reference = next(s for s in full_plan if s.dataset == "reference")
    placement = place_markers(subject.rest_points, subject.triangles, subject.weights, subject.bone_names,
                              y_min + 0.02, spec.dot_radius, rng,
                              visible=reference_visibility(subject, reference.pose, config, seed),
                              mirror=subject.mirror)
    # Seeds follow the scan's place in the full plan, so a scan's bytes do not depend on ``only``.
    keep = [i for i, s in enumerate(full_plan) if only is None or s.name in only or s.dataset == "reference"]
    plan = [full_plan[i] for i in keep]
    heldout = heldout_poses(preset, spec.heldout, rng)
    # session.toml first: it records that the folder is synth's, so a rerun after a crash may write into it again.
    _write_session_toml(out / SESSION_FILE, preset, seed, subject, spec, plan, frame)

    jobs = []
    for i, planned in zip(keep, plan, strict=True):
        painted = np.array([planned.dataset == "reference" or planned.dataset in s for s in placement.sets])
        jobs.append(ScanJob(out, i, planned, dict(subject.morph), seed, config, placement, painted, frame))
    outcomes = executor.map(_scan_one, jobs, label=f"scanning {len(jobs)} poses")
    if errors := failures(outcomes):
        raise errors[0]
    summaries = [o.value for o in outcomes]

    _write_markerset(out / "markerset.toml", placement, spec.dot_radius)
    _write_reference_labels(out / "labels" / "reference.csv", placement, summaries[0], frame)
    # Held-out poses and the motion take are motion capture: markers on both arms (docs/virtual-session.md).
    mocap = placement.with_mirrored_twins(subject.triangles, subject.mirror)
    _write_truth(out / "truth", preset, seed, subject, placement, mocap, plan, heldout, summaries[0]["joint_names"])
    take = write_take(out, subject, mocap, seed, summaries[0]["joint_names"])
    return {
        "root": str(out), "preset": preset, "scans": len(plan), "heldout": len(heldout),
        "points_per_scan": {s["name"]: s["points"] for s in summaries},
        "markers": len(placement.labels),
        "visible_markers": {s["name"]: (s["visible"], s["painted"]) for s in summaries},
        "motion": take,
    }


def _write_markerset(path: Path, placement: MarkerPlacement, dot_radius: float) -> None:
    mirrors = placement.mirrors or (None,) * len(placement.labels)
    doc = {
        "format": 1,
        "dot_radius_mm": round(dot_radius * 1000, 3),
        "colours": {name: list(rgb) for name, rgb in MARKER_COLOURS.items()},
        "markers": [{"label": lab, "colour": col, "joint": joint, "sets": list(sets)}
                    | ({"mirror": twin} if twin else {})
                    for lab, col, joint, sets, twin in zip(placement.labels, placement.colours, placement.joints,
                                                           placement.sets, mirrors, strict=True)],
    }
    header = "# Skin markers of the virtual subject (posable synth). Format: docs/file-formats.md\n"
    write_text_atomically(path, header + tomli_w.dumps(doc))


def _write_reference_labels(path: Path, placement: MarkerPlacement, reference: dict[str, Any],
                            frame: str = "posable") -> None:
    """The reference scan's hand labels: every dot a person can see, where they would click it (the
    centre of its samples), even a dot cut by a hole (:data:`CLICKABLE_SAMPLES`)."""
    rows = ["label,x,y,z"]
    for m, label in enumerate(placement.labels):
        if reference["clickable"][m]:
            x, y, z = _exported(reference["clicked"][m][None], frame)[0]
            rows.append(f"{label},{x:.6f},{y:.6f},{z:.6f}")
    write_text_atomically(path, "\n".join(rows) + "\n")


def _write_session_toml(path: Path, preset: str, seed: int, subject: Subject, spec: Preset,
                        plan: list[PlannedScan], frame: str = "posable") -> None:
    doc = {
        "format": 1,
        "name": f"virtual-{preset}-seed{seed}",
        "subject": "MakeHuman hm08 virtual subject (posable synth)",
        "units": "m" if frame == "posable" else "mm",
        "reference_scan": "reference",
        "markerset": "markerset.toml",
        "scanner": {"model": "posable virtual WB4 (4 heads)", "heads": 4,
                    "pitch_horizontal_mm": spec.pitch_horizontal * 1000,
                    "pitch_vertical_mm": spec.pitch_vertical * 1000,
                    "noise_mm": NOISE_SIGMA * 1000},
        "synth": {"preset": preset, "seed": seed, "morph": dict(sorted(subject.morph.items())),
                  "dot_radius_mm": spec.dot_radius * 1000,
                  "posable": __version__} | ({} if frame == "posable" else {"frame": frame}),
        "scans": [{"name": s.name, "file": f"scans/{s.name}.{'ply' if frame == 'posable' else 'obj'}",
                   "dataset": s.dataset,
                   **({"labels": "labels/reference.csv"} if s.dataset == "reference" else {})} for s in plan],
        "poses": {name: {k: float(v) for k, v in pose.items()} for name, pose in SESSION_POSES.items()},
    }
    header = "# A virtual scanning session written by 'posable synth'. Format: docs/file-formats.md\n"
    write_text_atomically(path, header + tomli_w.dumps(doc))


def _write_truth(folder: Path, preset: str, seed: int, subject: Subject, placement: MarkerPlacement,
                 mocap: MarkerPlacement, plan: list[PlannedScan], heldout: list[tuple[str, dict[str, float]]],
                 joint_names: list[str]) -> None:
    for name, pose in heldout:
        points = posing.posed_points(subject, pose)
        joints = posing.joint_centres(subject, pose)
        write_npz(folder / "heldout" / f"{name}.npz", {
            "surface": points.astype(np.float32),
            "joint_centres": np.array([joints[n] for n in joint_names]),
            "markers": mocap.positions(points, subject.triangles),
        })
    write_npz(folder / "subject.npz", {
        "rest_points": subject.rest_points,
        "triangles": subject.triangles,
        "quads": subject.faces,
        "marker_triangle": placement.triangle,
        "marker_barycentric": placement.barycentric,
    })
    index = {
        "format": TRUTH_FORMAT,
        "preset": preset,
        "seed": seed,
        "morph": dict(sorted(subject.morph.items())),
        "pose_parameters": list(POSE_PARAMETERS),
        "joint_names": joint_names,
        "marker_labels": list(placement.labels),
        "mocap_marker_labels": list(mocap.labels),
        "scans": {s.name: {"dataset": s.dataset, "pose": s.pose} for s in plan},
        "heldout": {name: {"pose": pose} for name, pose in heldout},
    }
    write_text_atomically(folder / "truth.json", json.dumps(index, indent=1, sort_keys=True) + "\n")
