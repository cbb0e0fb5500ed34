"""Labelling weakly supported segments: an arm folded at the elbow, with few forearm markers in view.

A synthetic chain (torso, upper arm, forearm, hand) with markers on the skin of each segment,
posed by rotations about the shoulder, elbow and wrist. Every test knows the true identity of
each dot, so a wrong label is caught, and a wrong trusted label fails.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.core.labelling import (
    Labelling,
    ScanLabels,
    estimate_joints,
    label_dots,
    label_unreferenced,
    learn_reference,
)

PARENT = np.array([-1, 0, 1, 2])  # torso, upper arm, forearm, hand
SHOULDER, ELBOW, WRIST = np.array([0.20, 0.0, 0.0]), np.array([0.50, 0.0, 0.0]), np.array([0.76, 0.0, 0.0])
JOINTS = np.array([[np.nan] * 3, SHOULDER, ELBOW, WRIST])
COLOURS = 8


def _ring(rng, start, stop, radius, count):
    """``count`` points on the skin of a cylinder along x from ``start`` to ``stop``, spread out."""
    x = np.linspace(start, stop, count)
    angle = np.arange(count) * 2.4 + rng.uniform(0, 0.3, count)  # golden-angle-like spread
    return np.stack([x, radius * np.cos(angle), radius * np.sin(angle)], axis=1)


def _arm(rng):
    """Reference marker positions, their colours and segments."""
    torso = np.stack([rng.uniform(-0.15, 0.15, 10), rng.uniform(-0.3, 0.3, 10), np.full(10, 0.1)], axis=1)
    parts = [torso, _ring(rng, 0.24, 0.46, 0.045, 8), _ring(rng, 0.54, 0.72, 0.035, 8),
             _ring(rng, 0.79, 0.93, 0.025, 6)]
    reference = np.concatenate(parts)
    segment = np.concatenate([np.full(len(p), g) for g, p in enumerate(parts)])
    colour = np.arange(len(reference)) % COLOURS
    return reference, colour, segment


def _rot(axis, degrees):
    return Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()


def _pose(reference, segment, shoulder=0.0, elbow=0.0, wrist=0.0):
    """Markers posed by rotations about the shoulder (y), elbow (z) and wrist (y), distal first;
    and each segment's rigid motion ``(R (4,3,3), t (4,3))``."""
    moved = reference.copy()
    rotations, translations = np.tile(np.eye(3), (4, 1, 1)), np.zeros((4, 3))
    for g, pivot, axis, angle in ((3, WRIST, (0, 1, 0), wrist), (2, ELBOW, (0, 0, 1), elbow),
                                  (1, SHOULDER, (0, 1, 0), shoulder)):
        rot = _rot(axis, angle)
        below = segment >= g
        moved[below] = (moved[below] - pivot) @ rot.T + pivot
        for h in range(g, 4):  # compose: x -> rot (R_h x + t_h - pivot) + pivot
            rotations[h], translations[h] = rot @ rotations[h], rot @ (translations[h] - pivot) + pivot
    return moved, rotations, translations


def _scan(reference, colour, segment, visible, rng, noise=0.001, **pose):
    """The dots of the visible markers, shuffled: ``(dots, dot colours, true marker per dot)``."""
    moved, _, _ = _pose(reference, segment, **pose)
    order = rng.permutation(np.flatnonzero(visible))
    return moved[order] + rng.normal(0, noise, (len(order), 3)), colour[order], order


def _visible(segment, counts):
    """The first ``counts[g]`` markers of each segment."""
    out = np.zeros(len(segment), dtype=bool)
    for g, n in enumerate(counts):
        out[np.flatnonzero(segment == g)[:n]] = True
    return out


def _check(result, truth):
    """No wrong label, trusted or doubtful; returns the trusted labels' true markers."""
    labelled = result.marker >= 0
    assert np.array_equal(result.marker[labelled], truth[labelled]), "a dot got a wrong label"
    return set(truth[labelled & ~result.doubtful].tolist())


@pytest.mark.parametrize("hand_markers", [4, 3])
def test_hand_is_labelled_when_the_forearm_cannot_be_fitted(hand_markers):
    """Two forearm markers fit no motion; four hand markers verify the hand's own motion, three
    (with no parent to hang on) do not: their labels are doubtful."""
    rng = np.random.default_rng(10)
    reference, colour, segment = _arm(rng)
    visible = _visible(segment, (10, 6, 2, hand_markers))
    dots, dot_colour, truth = _scan(reference, colour, segment, visible, rng, shoulder=20, elbow=130, wrist=-45)
    result = label_dots(reference, colour, segment, PARENT, np.ones(len(reference), bool), dots, dot_colour, rng)
    trusted = _check(result, truth)
    hand = set(np.flatnonzero(visible & (segment == 3)).tolist())
    assert not result.trusted[2]
    if hand_markers >= 4:
        assert hand <= trusted and result.trusted[3]
    else:
        assert not hand & trusted and not result.trusted[3]
        assert hand <= set(truth[result.marker >= 0].tolist())  # labelled, as doubtful


def test_folded_forearm_hinged_at_the_elbow():
    """130 degrees at the elbow; three forearm markers in view, the one near the elbow 15 mm off
    (stretched skin), so no three of them keep their distances: the forearm is found by turning
    about the elbow its trusted upper arm carries, and then the hand hangs on the forearm."""
    rng = np.random.default_rng(11)
    reference, colour, segment = _arm(rng)
    visible = _visible(segment, (10, 6, 3, 4))
    dots, dot_colour, truth = _scan(reference, colour, segment, visible, rng, shoulder=20, elbow=130, wrist=-45)
    first, second = (np.flatnonzero(truth == m)[0] for m in np.flatnonzero(segment == 2)[:2])
    stretch = dots[first] - dots[second]
    dots[first] += 0.015 * stretch / np.linalg.norm(stretch)  # the skin near the elbow stretched
    painted = np.ones(len(reference), bool)

    without = label_dots(reference, colour, segment, PARENT, painted, dots, dot_colour, np.random.default_rng(0))
    forearm = set(np.flatnonzero(visible & (segment == 2)).tolist())
    assert not forearm & _check(without, truth)  # no rigid triplet: the forearm stays unlabelled

    joints = JOINTS + np.array([0.0, 0.005, -0.005])  # an estimate off by 7 mm
    result = label_dots(reference, colour, segment, PARENT, painted, dots, dot_colour, np.random.default_rng(0),
                        joints=joints)
    trusted = _check(result, truth)
    assert forearm <= trusted and result.trusted[2]
    assert set(np.flatnonzero(visible & (segment == 3)).tolist()) <= trusted


def test_two_forearm_markers_held_at_both_ends():
    """Two forearm markers are trusted only when both joints hold the forearm: the upper arm at the
    elbow and the hand (verified by its own four markers) at the wrist."""
    rng = np.random.default_rng(12)
    reference, colour, segment = _arm(rng)
    painted = np.ones(len(reference), bool)
    forearm = np.flatnonzero(segment == 2)
    visible = _visible(segment, (10, 6, 0, 4))
    visible[forearm[[2, 5]]] = True
    dots, dot_colour, truth = _scan(reference, colour, segment, visible, rng, shoulder=10, elbow=120, wrist=30)
    result = label_dots(reference, colour, segment, PARENT, painted, dots, dot_colour, rng, joints=JOINTS)
    assert set(forearm[[2, 5]].tolist()) <= _check(result, truth)

    # Without the hand the two markers hang on the elbow only: labelled, but doubtful.
    keep = segment[truth] != 3
    result = label_dots(reference, colour, segment, PARENT, painted, dots[keep], dot_colour[keep], rng, joints=JOINTS)
    assert not set(forearm.tolist()) & _check(result, truth[keep])


@pytest.mark.parametrize("unseen_on, trusted", [(2, False), (0, True)])
def test_three_markers_and_a_marker_the_reference_did_not_see(unseen_on, trusted):
    """Three forearm markers hinged at the elbow, no hand in view. If the reference did not see a
    forearm marker of the colour of one of them, that dot could be it: doubtful. A torso marker of
    that colour (not a neighbour of the forearm) cannot."""
    rng = np.random.default_rng(13)
    reference, colour, segment = _arm(rng)
    visible = _visible(segment, (10, 6, 3, 0))
    dots, dot_colour, truth = _scan(reference, colour, segment, visible, rng, elbow=100)
    unseen = np.flatnonzero(segment == unseen_on)[-1]
    colour = colour.copy()
    colour[unseen] = colour[np.flatnonzero(segment == 2)[1]]
    dot_colour = colour[truth]
    partial = reference.copy()
    partial[unseen] = np.nan
    result = label_dots(partial, colour, segment, PARENT, np.ones(len(reference), bool), dots, dot_colour, rng,
                        joints=JOINTS)
    forearm = set(np.flatnonzero(visible & (segment == 2)).tolist())
    assert (forearm <= _check(result, truth)) == trusted


def _labelling(rotations, translations, inliers):
    return Labelling(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool), rotations, translations,
                     np.asarray(inliers), np.asarray(inliers) >= 3)


def test_estimate_joints_from_scans_that_verify_both_segments():
    rng = np.random.default_rng(14)
    reference, _, segment = _arm(rng)
    results = []
    for shoulder, elbow, wrist in ((0, 0, 0), (30, 90, -45), (60, 45, 30), (-20, 130, 10)):
        _, r, t = _pose(reference, segment, shoulder=shoulder, elbow=elbow, wrist=wrist)
        results.append(_labelling(r, t, [10, 6, 8, 6]))
    joints = estimate_joints(reference, segment, PARENT, results)
    assert np.isnan(joints[0]).all()
    # Each joint turns about one axis only here: any point on that axis will do (the estimate is
    # the one nearest the middle of the two segments' markers).
    for g, axis in ((1, 1), (2, 2), (3, 1)):
        assert np.linalg.norm(np.delete(joints[g] - JOINTS[g], axis)) < 1e-3
    # A joint no scan turned, or seen only in scans its markers do not verify, stays unknown.
    still = [_labelling(*_pose(reference, segment, shoulder=s)[1:], [10, 6, 8, 6]) for s in (0, 40)]
    assert np.isnan(estimate_joints(reference, segment, PARENT, still)[2]).all()
    weak = [_labelling(r.rotations, r.translations, [10, 6, 3, 6]) for r in results]
    assert np.isnan(estimate_joints(reference, segment, PARENT, weak)[2]).all()


def test_learn_reference_from_markers_the_reference_did_not_see():
    """A hand marker hidden in the reference scan, seen in three posed scans: the cross-scan pass
    names it, and its reference position comes back from the scans; then label_dots uses it."""
    rng = np.random.default_rng(15)
    reference, colour, segment = _arm(rng)
    hidden = np.flatnonzero(segment == 3)[2]
    partial = reference.copy()
    partial[hidden] = np.nan
    painted = np.ones(len(reference), bool)
    scans, truths = [], []
    for wrist in (-45, 30, 0):
        dots, dot_colour, truth = _scan(reference, colour, segment, np.ones(len(reference), bool), rng, elbow=60,
                                        wrist=wrist)
        result = label_dots(partial, colour, segment, PARENT, painted, dots, dot_colour, rng)
        scans.append(ScanLabels(dots, dot_colour, painted, result))
        truths.append(truth)
    named = label_unreferenced(partial, colour, segment, PARENT, scans)
    for marker, truth in zip(named, truths, strict=True):
        labelled = marker >= 0
        assert np.array_equal(marker[labelled], truth[labelled])
        assert hidden in marker
    learned = learn_reference(partial, segment, scans, named)
    assert np.linalg.norm(learned[hidden] - reference[hidden]) < 0.003
    assert np.array_equal(learned[np.arange(len(reference)) != hidden], partial[np.arange(len(reference)) != hidden])


def test_session_rounds_label_the_folded_arm():
    """The markers stage's rounds: joints from the scans that verify both sides, a hand marker the
    reference did not see learned from the scans that name it; then the folded scan (three forearm
    markers, one of them stretched; four hand markers, one of them the learned one) is labelled."""
    from types import SimpleNamespace

    from pipeline.executor import make_executor
    from pipeline.session import ScanSpec
    from pipeline.stages.markers import MarkerModel, relabel_session

    rng = np.random.default_rng(16)
    reference, colour, segment = _arm(rng)
    n = len(reference)
    hand = np.flatnonzero(segment == 3)
    hidden = hand[2]  # away from the wrist: near it, it could as well ride on the forearm
    partial = reference.copy()
    partial[hidden] = np.nan
    model = MarkerModel(labels=tuple(f"M{k:02d}" for k in range(n)), joints=("j",) * n, colour_names=("c",) * COLOURS,
                        palette=np.zeros((COLOURS, 3)), colour=colour, segment=segment, segment_parent=PARENT,
                        sets=(("arm",),) * n, dot_radius=0.006)
    painted = np.ones(n, bool)
    poses = [dict(elbow=0, wrist=-45), dict(elbow=90, wrist=30), dict(shoulder=30, elbow=45, wrist=-30),
             dict(shoulder=-20, elbow=100, wrist=40)]
    scans, truths = [], []
    for pose in poses:
        dots, dot_colour, truth = _scan(reference, colour, segment, painted, rng, **pose)
        scans.append(ScanLabels(dots, dot_colour, painted, label_dots(partial, colour, segment, PARENT, painted, dots,
                                                                      dot_colour, rng)))
        truths.append(truth)
    visible = _visible(segment, (10, 6, 3, 0))
    visible[hand[:4]] = True
    dots, dot_colour, truth = _scan(reference, colour, segment, visible, rng, shoulder=20, elbow=130, wrist=-45)
    first, second = (np.flatnonzero(truth == m)[0] for m in np.flatnonzero(segment == 2)[:2])
    dots[first] += 0.015 * (dots[first] - dots[second]) / np.linalg.norm(dots[first] - dots[second])
    folded = label_dots(partial, colour, segment, PARENT, painted, dots, dot_colour, rng)
    scans.append(ScanLabels(dots, dot_colour, painted, folded))
    truths.append(truth)
    assert not set(np.flatnonzero(segment >= 2).tolist()) & _check(folded, truth)  # before: nothing below the elbow

    specs = [ScanSpec(f"scan_{k}", "arm", None, None, None) for k in range(len(scans))]
    final, known = relabel_session(SimpleNamespace(executor=make_executor(1)), model, partial, specs, scans)
    assert np.linalg.norm(known[hidden] - reference[hidden]) < 0.003
    for result, truth in zip(final, truths, strict=True):
        _check(result.result, truth)
    below_elbow = set(np.flatnonzero(visible & (segment >= 2)).tolist())
    assert below_elbow <= _check(final[-1].result, truth)
