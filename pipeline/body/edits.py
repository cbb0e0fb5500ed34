"""Edits of the rig (paper §6, Fig. 8): bone lengths and girth, applied to the skeleton and the cage.

Bone lengths (``{"forearm_length": -0.06}``, metres, left and right together) move the bone's joint along
its translation from the parent; girth (``girth=0.8`` or ``{"arm": 1.2}``) scales control points about their
ring's centre. Pure numpy; docs/posable-body.md shows the figures.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.body import BONES
from pipeline.body.data import DATASETS, BodyData
from pipeline.core.cage import influence_matrix
from pipeline.core.kinematics import Kinematics
from pipeline.core.kinematics import frames as kinematic_frames

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

GIRTH_REGIONS = DATASETS
"""Keys of a per-region ``girth``: a control point takes the mean factor of its faces' data sets."""



@dataclass(frozen=True)
class EditedRig:
    """What :func:`edit_rig` returns: ``kinematics``, ``bind (J, 4, 4)`` and ``cage_points (C, 3)`` edited."""

    kinematics: Kinematics
    bind: Array
    cage_points: Array


def _subtree(parents: IntArray, j: int) -> NDArray[np.bool_]:
    below = np.zeros(len(parents), dtype=bool)
    below[j] = True
    for i in range(len(parents)):  # parents precede children
        if parents[i] >= 0 and below[parents[i]]:
            below[i] = True
    return below


def edit_rig(data: BodyData, edits: Mapping[str, float] | None = None,
             girth: float | Mapping[str, float] | None = None) -> EditedRig:
    """The skeleton and cage with bones lengthened and the body made thinner or fatter (paper Fig. 8).

    ``edits``: ``{"<bone>_length": delta}``, metres added to the bone's length (negative shortens), for the bones
    of :data:`BONES`; a sided bone changes on both sides. The bone's translation keeps its direction. Control
    points ride along: a point whose joints all hang below the bone's end joint moves by ``delta`` along the bone
    (the hand with the wrist); a point on the joints the bone hangs from (through zero-length bones: the forearm
    twist sits on the elbow) moves by ``delta`` times its position along the bone, clipped to [0, 1] (the
    forearm's rings stretch evenly); other points stay. ``girth``: a factor (``0.8``: 20 % thinner) for every
    control point, or ``{"arm": f, "shoulder": f, "torso": f}`` (missing regions 1): each point's offset from its
    ring's centre (the mean of the ring's points, after the bone edits) is scaled by the mean factor of its
    faces' data sets. Displacements are kept: they are detail along the normal of the edited template.
    """
    edits = dict(edits or {})
    names = list(data.joint_names)
    parents = data.parents
    trans = data.kinematics.bone_translations.copy()
    bind_pos = data.bind[:, :3, 3]
    shifts = np.zeros_like(data.cage_points)
    w = influence_matrix(data.joint_indices, data.joint_weights, len(names)).toarray() > 0  # (C, J)
    for key, value in edits.items():
        bone = key.removesuffix("_length")
        if not key.endswith("_length") or bone not in BONES:
            raise ValueError(f"edits: unknown key {key!r} (known: {', '.join(b + '_length' for b in BONES)})")
        delta = float(value)
        if not np.isfinite(delta):
            raise ValueError(f"edits: {key} must be a finite number of metres, got {value!r}")
        joint, sided = BONES[bone]
        for name in ([f"l_{joint}", f"r_{joint}"] if sided else [joint]):
            b = names.index(name)
            length = float(np.linalg.norm(trans[b]))
            if length + delta <= 1e-6:
                raise ValueError(f"edits: {key} = {delta} m would make the {length:.3f} m bone {name} vanish")
            trans[b] *= (length + delta) / length
            a = int(parents[b])
            direction = bind_pos[b] - bind_pos[a]
            direction /= np.linalg.norm(direction)
            top = a  # climb zero-length bones: what the bone hangs from
            while parents[top] >= 0 and np.linalg.norm(data.kinematics.bone_translations[top]) < 1e-6:
                top = int(parents[top])
            below_b, below_top = _subtree(parents, b), _subtree(parents, top)
            rigid = ~(w & ~below_b[None, :]).any(axis=1)
            along = ~(w & ~below_top[None, :]).any(axis=1) & ~rigid
            s = np.clip((data.cage_points - bind_pos[a]) @ direction / length, 0.0, 1.0)
            shifts += delta * direction * np.where(rigid, 1.0, np.where(along, s, 0.0))[:, None]
    kin = Kinematics(trans, data.kinematics.axes.copy())
    # New bind frames: the reference pose's frames with the new bones, applied relative to the old ones.
    old = kinematic_frames(parents, data.kinematics, data.reference_pose)[0]
    new = kinematic_frames(parents, kin, data.reference_pose)[0]
    bind = np.einsum("jab,jbc,jcd->jad", new, np.linalg.inv(old), data.bind)
    points = data.cage_points + shifts
    if girth is not None:
        factors = _girth_factors(data, girth)
        rings = [n.split(".", 1)[0] for n in data.point_names]
        out = points.copy()
        for ring in sorted(set(rings)):
            members = np.array([r == ring for r in rings])
            centre = points[members].mean(axis=0)
            out[members] = centre + factors[members, None] * (points[members] - centre)
        points = out
    return EditedRig(kin, bind, points)


def _girth_factors(data: BodyData, girth: float | Mapping[str, float]) -> Array:
    if isinstance(girth, Mapping):
        unknown = sorted(set(girth) - set(GIRTH_REGIONS))
        if unknown:
            raise ValueError(f"girth: unknown region {unknown[0]!r} (known: {', '.join(GIRTH_REGIONS)})")
        table = {r: float(girth.get(r, 1.0)) for r in GIRTH_REGIONS}
    else:
        table = dict.fromkeys(GIRTH_REGIONS, float(girth))
    if not all(np.isfinite(v) and v > 0 for v in table.values()):
        raise ValueError(f"girth: factors must be positive, got {girth!r}")
    face_factor = np.array([np.mean([table[d] for d in sets]) for sets in data.face_datasets])
    total = np.zeros(len(data.cage_points))
    count = np.zeros(len(data.cage_points))
    np.add.at(total, data.cage_faces.ravel(), np.repeat(face_factor, 4))
    np.add.at(count, data.cage_faces.ravel(), 1.0)
    return total / np.maximum(count, 1.0)
