"""The scanner's frame -> posable's frame, found from the reference scan's hand-labelled markers.

posable works in its own frame (docs/design.md, "Conventions"): metres, Y up, the subject facing +Z with its left
side towards +X, the midline at ``x = 0`` and the hips near the origin, where the skeleton template's base sits. A
studio's scanner hands scans over in any right-handed frame and length unit. The reference scan's labelled markers
ride on known joints whose rest positions the template gives, so a fit of the markers to their joints' template
positions finds the scanner's frame:

- a weighted Umeyama (similarity Procrustes) fit, each joint weighing the same whatever its marker count, gives a
  rough rotation, the markers' scale (metres per scanner unit, checked against the declared units) and the
  translation. The markers sit 5-24 cm off (mostly above) their joints, so this rotation is only good to 5-15
  degrees: it gives signs, not axes;
- the lateral axis (posable's +X) is the mean left-minus-right vector of the mirror pairs (markers painted at
  each other's mirror image across the midline), which the markers' offsets do not bias (0.05 degrees measured);
- the up axis is the long axis of the pairs' midpoints in the midline plane (the upright trunk; 0.6 degrees
  measured), snapped to the nearest scanner axis when within :data:`SNAP_DEGREES` (scanners stand level), or the
  session's ``up``;
- front is lateral x up (right-handed), or the session's ``front``;
- the translation is the fit's, with its lateral part set so the mirror pairs' midpoints lie on ``x = 0``.

The scale applied is the declared units' (the subject's size is what was measured, not the template's); the
markers' own scale only checks the units (:func:`units_problem`). Pure numpy: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

AXES: dict[str, tuple[float, float, float]] = {
    "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0), "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0)}
"""The scanner axes a session's ``up`` and ``front`` may name."""
SNAP_DEGREES = 10.0
"""A fitted up axis within this of a scanner axis is that axis (scanners stand level)."""
UNIT_TOLERANCE = 1.6
"""The markers' scale may differ from the declared units' by this factor (a subject is not the template's size);
the nearest unit slip, 2.54x, lies beyond it."""
SLIPS = {10.0: "10x", 2.54: "2.54x (inches)", 25.4: "25.4x (inches and millimetres)", 100.0: "100x", 1000.0: "1000x"}


@dataclass(frozen=True)
class SubjectFrame:
    """How scanner coordinates become posable's: ``p_posable = matrix @ (p_scanner, 1)``.

    ``matrix (4, 4)``: scanner units in, metres out, column vectors; ``rotation (3, 3)`` (proper, rows: the scanner
    directions that become posable's +X, +Y, +Z); ``translation (3,)`` metres; ``metres_per_unit``: the declared
    units' scale (applied); ``marker_scale``: the metres per scanner unit the markers' fit implies (checked only);
    ``up`` and ``front (3,)``: the scanner directions of posable's +Y and +Z; ``up_snapped``: up was snapped to a
    scanner axis; ``angle_deg``: the rotation's angle; ``offset_m``: ``|translation|`` metres.
    """

    matrix: Array
    rotation: Array
    translation: Array
    metres_per_unit: float
    marker_scale: float
    up: Array
    front: Array
    up_snapped: bool

    @property
    def angle_deg(self) -> float:
        return float(np.degrees(np.arccos(np.clip((np.trace(self.rotation) - 1.0) / 2.0, -1.0, 1.0))))

    @property
    def offset_m(self) -> float:
        return float(np.linalg.norm(self.translation))

    def apply(self, points: Array) -> Array:
        """``points (N, 3)`` scanner units -> ``(N, 3)`` metres in posable's frame."""
        return np.asarray(points, dtype=np.float64) @ self.matrix[:3, :3].T + self.matrix[:3, 3]


def similarity(rotation: Array, scale: float, translation: Array) -> Array:
    """The ``(4, 4)`` matrix of ``p -> scale * rotation @ p + translation``."""
    out = np.eye(4)
    out[:3, :3] = scale * np.asarray(rotation, dtype=np.float64)
    out[:3, 3] = translation
    return out


def units_only(metres_per_unit: float) -> SubjectFrame:
    """posable's frame as given: only the units converted (no labels to fit, or a fit already within tolerance)."""
    eye = np.eye(3)
    return SubjectFrame(similarity(eye, metres_per_unit, np.zeros(3)), eye, np.zeros(3), metres_per_unit,
                        metres_per_unit, eye[1].copy(), eye[2].copy(), False)


def weighted_umeyama(source: Array, target: Array, weights: Array) -> tuple[Array, float, Array]:
    """The similarity ``target ~ s R source + t`` of least weighted squares (Umeyama 1991).

    ``source, target (M, 3)``; ``weights (M,)`` non-negative, not all zero. Returns ``(R (3, 3) proper, s, t (3,))``.
    """
    w = np.asarray(weights, dtype=np.float64) / np.sum(weights)
    mu_s, mu_t = w @ source, w @ target
    a, b = source - mu_s, target - mu_t
    cov = (b * w[:, None]).T @ a
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    sign[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    rotation = u @ np.diag(sign) @ vt
    var = float(w @ np.einsum("ij,ij->i", a, a))
    scale = float(np.sum(d * sign) / var) if var > 0 else 1.0
    return rotation, scale, mu_t - scale * rotation @ mu_s


def _unit(v: Array) -> Array:
    n = np.linalg.norm(v)
    if not n > 1e-12:
        raise ValueError("degenerate marker layout: no direction to fit")
    return v / n


def fit_subject_frame(markers: Array, targets: Array, joint: NDArray[np.int64], pairs: NDArray[np.int64],
                      metres_per_unit: float, up: str | None = None, front: str | None = None,
                      snap_degrees: float = SNAP_DEGREES) -> SubjectFrame:
    """The scanner-to-posable transform from the reference scan's labelled markers.

    ``markers (M, 3)``: labelled positions, scanner units; ``targets (M, 3)``: each marker's joint's rest position
    in the template, metres, posable's frame; ``joint (M,)``: each marker's joint index (each joint weighs the
    same in the fit); ``pairs (K, 2)``: rows of marker indices painted as mirror images (either order; may be
    empty); ``metres_per_unit``: the declared units; ``up`` / ``front``: the scanner axes (:data:`AXES` names) the
    session gives, or None to find them; ``snap_degrees``: how near a scanner axis a found up axis is snapped to it
    (:data:`SNAP_DEGREES`; 0: never). Needs markers on at least three joints not on one line.
    """
    markers = np.asarray(markers, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    _, inverse, counts = np.unique(joint, return_inverse=True, return_counts=True)
    weights = 1.0 / counts[inverse]
    rough, scale, _ = weighted_umeyama(markers, targets, weights)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    given_front = None if front is None else np.array(AXES[front])

    # lateral (posable's +X): the pairs' mean left-minus-right, each pair's sign from the rough fit
    lateral = rough[0]
    if len(pairs):
        across = markers[pairs[:, 0]] - markers[pairs[:, 1]]
        across *= np.where(across @ rough[0] < 0.0, -1.0, 1.0)[:, None]
        lateral = across.sum(axis=0)
    if given_front is not None:
        lateral = lateral - (lateral @ given_front) * given_front
    lateral = _unit(lateral)

    # up (posable's +Y): the session's; or the long axis of the pairs' midpoints in the midline plane (the trunk
    # stands upright; the rough fit tilts by the markers' offsets above their joints, 7-12 degrees measured)
    snapped = False
    if up is not None:
        up_axis = np.array(AXES[up])
    else:
        up_axis = rough[1]
        if len(pairs) >= 3:
            middle = 0.5 * (markers[pairs[:, 0]] + markers[pairs[:, 1]])
            middle = middle - middle.mean(axis=0)
            middle = middle - np.outer(middle @ lateral, lateral)
            long_axis = np.linalg.eigh(middle.T @ middle)[1][:, -1]
            up_axis = long_axis if long_axis @ rough[1] >= 0.0 else -long_axis
        up_axis = _unit(up_axis - (up_axis @ lateral) * lateral)
        if given_front is not None:
            up_axis = _unit(np.cross(given_front, lateral))
        i = int(np.argmax(np.abs(up_axis)))
        nearest = np.sign(up_axis[i]) * np.eye(3)[i]
        if np.degrees(np.arccos(np.clip(nearest @ up_axis, -1.0, 1.0))) <= snap_degrees:
            up_axis, snapped = nearest, True

    if given_front is not None:
        front_axis = given_front
        lateral = _unit(np.cross(up_axis, front_axis))
    else:
        lateral = _unit(lateral - (lateral @ up_axis) * up_axis)
        front_axis = np.cross(lateral, up_axis)
    rotation = np.stack([lateral, up_axis, front_axis])

    moved = markers @ rotation.T * metres_per_unit
    translation = weights @ (targets - moved) / weights.sum()
    if len(pairs):
        middle = 0.5 * (moved[pairs[:, 0]] + moved[pairs[:, 1]])
        translation[0] = -float(middle[:, 0].mean())
    return SubjectFrame(similarity(rotation, metres_per_unit, translation), rotation, translation,
                        metres_per_unit, scale, up_axis, front_axis, snapped)


def within(frame: SubjectFrame, degrees: float, metres: float) -> bool:
    """True when ``frame``'s rotation is within ``degrees`` of the identity and its translation within ``metres``."""
    return frame.angle_deg <= degrees and frame.offset_m <= metres


def units_problem(marker_scale: float, metres_per_unit: float, units_to_metres: dict[str, float]) -> str | None:
    """None when the markers' scale agrees with the declared units (within :data:`UNIT_TOLERANCE`); otherwise a
    sentence naming the slip and the likely units (``units_to_metres``: unit name -> metres)."""
    ratio = marker_scale / metres_per_unit
    if 1.0 / UNIT_TOLERANCE <= ratio <= UNIT_TOLERANCE:
        return None
    factor = min(SLIPS, key=lambda f: abs(np.log(max(ratio, 1.0 / ratio) / f)))
    likely = min(units_to_metres, key=lambda u: abs(np.log(marker_scale / units_to_metres[u])))
    way = "larger" if ratio < 1.0 else "smaller"
    return (f"its labelled markers are about {factor} {way} than a person in the declared units "
            f"(they fit {marker_scale:.3g} m per unit): the scans look like they are in '{likely}'")


def describe(frame: SubjectFrame, units: str) -> str:
    """The ingest summary's words for a found frame: "Z up, facing -X, 1.52 m off the origin, mm"."""
    def axis_name(v: Array) -> str:
        i = int(np.argmax(np.abs(v)))
        name = ("-" if v[i] < 0 else "") + "XYZ"[i]
        off = float(np.degrees(np.arccos(min(abs(v[i]), 1.0))))
        return name if off < 1.0 else f"{name} ({off:.0f} deg off)"
    return (f"{axis_name(frame.up)} up{' (snapped)' if frame.up_snapped else ''}, facing {axis_name(frame.front)}, "
            f"{frame.offset_m:.2f} m off the origin, {units}")
