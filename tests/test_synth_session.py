"""The virtual scan session: scans on the true surface, occlusion holes, marker dots, determinism."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.core.closest import distance_to_mesh
from pipeline.formats.meshes import read_scan_mesh
from pipeline.session import load_session, read_labels
from pipeline.synth.markerplan import ARM_SHOULDER_REGIONS, MARKER_COLOURS, TORSO_REGIONS, place_markers
from pipeline.synth.presets import PRESETS
from pipeline.synth.session import NOISE_SIGMA, scanned_height_range, synthesize
from pipeline.synth.subject import load_subject

SCANS = ("arm_12", "shoulder_05", "torso_01")  # elbow bent 130 deg; arm lowered 45 deg; torso twisted


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("virtual") / "session"
    synthesize(root, "quick", seed=3, only=SCANS)
    return root


def _truth(session: Path, scan: str) -> dict[str, np.ndarray]:
    with np.load(session / "truth" / "scans" / f"{scan}.npz") as data:
        return {k: data[k] for k in data.files}


def test_session_is_valid_and_complete(session):
    s = load_session(session)
    assert [x.name for x in s.scans] == ["reference", *SCANS]
    assert {x.dataset for x in s.scans} == {"reference", "arm", "shoulder", "torso"}
    # §2.3's 48 and 90, and the chest's and the girdle's 16 stay painted for the torso scans.
    assert len(s.markerset.for_dataset("arm")) == 48 and len(s.markerset.for_dataset("torso")) == 90 + 16
    assert {m.label[:4] for m in s.markerset.markers if set(m.sets) >= {"arm", "torso"}} == {"CHST", "LCLV"}
    assert set(s.poses) >= {"reach", "shrug", "twist"}
    labels = read_labels(s.scan("reference").labels, s.markerset)
    assert len(labels) >= 0.7 * len(s.markerset.markers)  # the rest are occluded or grazing
    truth = json.loads((session / "truth" / "truth.json").read_text())
    assert len(truth["heldout"]) >= 12 and truth["scans"]["arm_12"]["pose"]["l_elbow_bend"] == 130


def test_scan_points_lie_on_true_surface(session):
    with np.load(session / "truth" / "subject.npz") as subject:
        triangles = subject["triangles"]
    for scan in ("reference", "torso_01"):
        mesh = read_scan_mesh(session / "scans" / f"{scan}.ply")
        sample = mesh.points[:: max(1, len(mesh.points) // 3000)]
        distance, _ = distance_to_mesh(sample, _truth(session, scan)["surface"].astype(np.float64), triangles)
        # Range noise is along the laser ray; float32 storage adds ~1e-7 m.
        assert np.percentile(distance, 99.9) < 4 * NOISE_SIGMA + 1e-5, scan
        assert 0.3 * NOISE_SIGMA < np.std(distance) < 1.5 * NOISE_SIGMA


def _coverage_near(scan_points: np.ndarray, surface: np.ndarray, centre: np.ndarray, radius: float) -> float:
    """Share of the true surface's vertices within ``radius`` of ``centre`` with a scan sample nearby."""
    ids = np.flatnonzero(np.linalg.norm(surface - centre, axis=1) < radius)
    return float((cKDTree(scan_points).query(surface[ids], distance_upper_bound=0.012)[0] < np.inf).mean())


def test_occluded_creases_become_holes(session):
    """The inside of a bent elbow and the armpit of an arm held at the side are not scanned."""
    from pipeline.synth import posing
    from pipeline.synth.scanner import ScannerConfig, scan
    from pipeline.synth.session import scanned_height_range
    from pipeline.synth.subject import load_subject

    subject = load_subject({})
    truth = json.loads((session / "truth" / "truth.json").read_text())
    coverage = {}
    for name in ("reference", "arm_12"):
        elbow = posing.joint_centres(subject, truth["scans"][name]["pose"])["lowerarm01.L"]
        points = read_scan_mesh(session / "scans" / f"{name}.ply").points
        coverage[name] = _coverage_near(points, _truth(session, name)["surface"].astype(np.float64), elbow, 0.08)
    assert coverage["arm_12"] < coverage["reference"] - 0.15, coverage  # elbow bent 130 degrees

    quick = PRESETS["quick"]
    y_min, y_max = scanned_height_range(subject)
    config = ScannerConfig(y_min=y_min, y_max=y_max, pitch_horizontal=quick.pitch_horizontal,
                           pitch_vertical=quick.pitch_vertical)
    # The armpit (skin within 5 cm of a point 6 cm below the shoulder joint, chosen at neutral)
    # with the arm lowered to the side: the scanner's laser reaches little of it.
    neutral = posing.posed_points(subject, {})
    axilla = np.linalg.norm(neutral - (posing.joint_centres(subject, {})["upperarm01.L"] - [0, 0.06, 0]), axis=1) < 0.05
    down = {"l_shoulder_abduction": -80.0}
    surface = posing.posed_points(subject, down)
    result = scan(surface, subject.triangles, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), config,
                  np.random.default_rng(0))
    hit = np.zeros(len(surface), bool)
    hit[subject.triangles[result.triangle].ravel()] = True  # vertices of the triangles the laser hit
    from pipeline.synth.subject import region_vertices

    torso = region_vertices(subject, "torso")
    assert axilla.sum() >= 10
    assert hit[axilla].mean() < 0.5 * hit[torso].mean(), (hit[axilla].mean(), hit[torso].mean())


def test_visible_marker_dots_have_their_colour(session):
    s = load_session(session)
    for scan in ("reference", "arm_12"):
        truth = _truth(session, scan)
        mesh = read_scan_mesh(session / "scans" / f"{scan}.ply")
        tree = cKDTree(mesh.points)
        visible = np.flatnonzero(truth["marker_visible"])
        assert len(visible) >= 0.35 * truth["marker_painted"].sum()  # arms are often occluded
        radius = s.synth["dot_radius_mm"] / 1000
        for m in visible:
            near = tree.query_ball_point(truth["markers"][m], r=radius * 0.8)
            rgb = np.array(MARKER_COLOURS[s.markerset.markers[m].colour], dtype=np.float64)
            colour_error = np.abs(mesh.colours[near].astype(np.float64) - rgb).max(axis=1)
            assert (colour_error < 40).mean() > 0.5, (scan, s.markerset.markers[m].label)
        unpainted = np.flatnonzero(~truth["marker_painted"])
        for m in unpainted[:10]:  # torso markers are not painted in an arm scan
            near = tree.query_ball_point(truth["markers"][m], r=radius * 0.5)
            rgb = np.array(MARKER_COLOURS[s.markerset.markers[m].colour], dtype=np.float64)
            assert not near or (np.abs(mesh.colours[near] - rgb).max(axis=1) < 40).mean() < 0.5


def test_same_seed_same_bytes(session, tmp_path):
    again = tmp_path / "again"
    synthesize(again, "quick", seed=3, only=("torso_01",))
    for rel in ("scans/reference.ply", "scans/torso_01.ply", "markerset.toml", "labels/reference.csv",
                "truth/scans/torso_01.npz", "truth/heldout/heldout_01.npz", "truth/subject.npz"):
        assert (again / rel).read_bytes() == (session / rel).read_bytes(), rel
    other = tmp_path / "other"
    synthesize(other, "quick", seed=4, only=("torso_01",))
    assert (other / "scans/torso_01.ply").read_bytes() != (session / "scans/torso_01.ply").read_bytes()


@pytest.mark.parametrize("morph", [{}, {"height": 0.0}])
def test_markers_sit_on_skin_their_joint_carries(morph):
    """Each marker where its joint's bones hold at least the region's share of the skin weight and
    the neighbouring segment's at most its limit (docs/solve-accuracy.md), dots apart, 48 + 90 (and the
    chest's and girdle's 16 also painted for the torso)."""
    subject = load_subject(morph)
    y_min, _ = scanned_height_range(subject)
    radius = PRESETS["quick"].dot_radius
    placement = place_markers(subject.rest_points, subject.triangles, subject.weights, subject.bone_names,
                              y_min + 0.02, radius, np.random.default_rng(0), mirror=subject.mirror)
    weights = subject.weights.toarray()
    corners = subject.triangles[placement.triangle]
    at = np.einsum("mk,mkb->mb", placement.barycentric, weights[corners])  # skin weights at each marker
    index = {name: b for b, name in enumerate(subject.bone_names)}
    joints = np.array(placement.joints)
    prefixes = np.array([label[:4] for label in placement.labels])
    for painted, regions in (("arm", ARM_SHOULDER_REGIONS), ("torso", TORSO_REGIONS)):
        in_set = np.array([painted in sets for sets in placement.sets])
        own = np.array([painted in sets and prefix in {r.prefix for r in regions}
                        for sets, prefix in zip(placement.sets, prefixes, strict=True)])
        assert own.sum() == sum(r.count for r in regions) == (48 if painted == "arm" else 90)
        also = sum(r.count for r in ARM_SHOULDER_REGIONS if painted in r.also_painted)
        assert in_set.sum() == own.sum() + also
        for r in regions:
            mine = in_set & (joints == r.joint) & (prefixes == r.prefix)
            assert mine.sum() == r.count, r.prefix
            share = at[mine][:, [index[b] for b in r.bones]].sum(axis=1)
            assert share.min() >= r.min_share - 1e-9, r.prefix
            if r.other:
                assert at[mine][:, [index[b] for b in r.other]].sum(axis=1).max() <= r.max_other + 1e-9, r.prefix
    positions = placement.positions(subject.rest_points, subject.triangles)
    gaps = np.linalg.norm(positions[:, None] - positions[None], axis=2) + np.eye(len(positions))
    assert gaps.min() >= 0.75 * 4 * radius - 1e-9
    # The midline's segments carry mirror pairs: odd labels on the left, each even one its mirror image.
    for r in ARM_SHOULDER_REGIONS + TORSO_REGIONS:
        mine = np.flatnonzero((joints == r.joint) & (prefixes == r.prefix))
        if not r.paired:
            continue
        left, right = positions[mine[0::2]], positions[mine[1::2]]
        assert (left[:, 0] > 0).all(), r.prefix
        np.testing.assert_allclose(right, left * np.array([-1.0, 1.0, 1.0]), atol=1e-9)
        # ... and the markerset says so, both ways round (the solve pins the midline with them).
        pairs = [(placement.labels[a], placement.labels[b]) for a, b in zip(mine[0::2], mine[1::2], strict=True)]
        assert all(placement.mirrors[placement.labels.index(a)] == b for a, b in pairs), r.prefix
        assert all(placement.mirrors[placement.labels.index(b)] == a for a, b in pairs), r.prefix
    assert sum(m is not None for m in placement.mirrors) == 90 + 12
    assert {r.prefix for r in TORSO_REGIONS + ARM_SHOULDER_REGIONS if r.paired} == {"PELV", "WAIS", "ABDO", "CHST"}


def test_the_reference_scan_sees_the_markers(session):
    """Markers go where the reference scan will see them (the scan a person labels): at least 125 of the 138 are
    visible in this session's reference scan (noise and grazing dropouts hide a few; docs/design.md, "Virtual
    markers where the reference scan sees them")."""
    truth = _truth(session, "reference")
    assert truth["marker_painted"].all()
    assert truth["marker_visible"].sum() >= 125, int(truth["marker_visible"].sum())


def test_mocap_twins_mirror_the_left_markers(session):
    """The held-out poses' markers: the scans' markers, then a twin of each left-arm marker at the mirror image
    of its skin point (exact at the rest pose, which is mirror-symmetric)."""
    subject = load_subject({})
    y_min, _ = scanned_height_range(subject)
    placement = place_markers(subject.rest_points, subject.triangles, subject.weights, subject.bone_names,
                              y_min + 0.02, PRESETS["quick"].dot_radius, np.random.default_rng(0))
    mocap = placement.with_mirrored_twins(subject.triangles, subject.mirror)
    left = [m for m, j in enumerate(placement.joints) if j.startswith("l_")]
    assert len(left) == 36 and mocap.labels[:len(placement.labels)] == placement.labels
    assert [mocap.labels[len(placement.labels) + i] for i in range(3)] == ["R" + placement.labels[m][1:]
                                                                          for m in left[:3]]
    assert all(j.startswith("r_") for j in mocap.joints[len(placement.labels):])
    assert all(sets == () for sets in mocap.sets[len(placement.labels):])
    rest = mocap.positions(subject.rest_points, subject.triangles)
    twins = rest[len(placement.labels):]
    np.testing.assert_allclose(twins, rest[left] * np.array([-1.0, 1.0, 1.0]), atol=1e-9)
    truth = json.loads((session / "truth" / "truth.json").read_text())
    assert truth["mocap_marker_labels"][:138] == truth["marker_labels"] and len(truth["mocap_marker_labels"]) == 174
    with np.load(session / "truth" / "heldout" / "heldout_01.npz") as held:
        assert held["markers"].shape == (174, 3)


def test_cli_rejects_bad_morph(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "synth", str(tmp_path / "s"), "--morph",
                           "muscle=7"], capture_output=True, text=True)
    assert proc.returncode == 2 and "muscle" in proc.stderr and "Traceback" not in proc.stderr


def test_distance_to_mesh_matches_brute_force():
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(30, 3))
    triangles = rng.integers(0, 30, size=(20, 3))
    triangles = triangles[(triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])
                          & (triangles[:, 0] != triangles[:, 2])]
    points = rng.normal(size=(200, 3)) * 2
    distance, _ = distance_to_mesh(points, vertices, triangles, candidates=len(triangles))
    # Brute force: dense barycentric sampling of every triangle bounds the distance from above.
    u, v = np.meshgrid(np.linspace(0, 1, 60), np.linspace(0, 1, 60))
    keep = u + v <= 1
    bary = np.stack([1 - u[keep] - v[keep], u[keep], v[keep]], axis=1)
    samples = np.einsum("sk,tkd->tsd", bary, vertices[triangles]).reshape(-1, 3)
    dense = cKDTree(samples).query(points)[0]
    assert np.all(distance <= dense + 1e-12)
    assert np.all(dense - distance < 0.05)
