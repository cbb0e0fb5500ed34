"""Pose helpers of the posable body: one pose from many, many from one, mirrored and blended poses.

Poses are :class:`pipeline.core.kinematics.Poses` (rotations ``(F, J, 4)`` ``w, x, y, z`` relative to the parent,
axis angles ``(F, J)`` radians, base translations ``(F, 3)`` metres). Pure numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.core import posespace as ps
from pipeline.core.kinematics import Poses
from pipeline.core.rotations import quat_slerp

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

def single_pose(pose: Poses) -> Poses:
    """``pose`` checked to hold exactly one pose (``len(pose) == 1``)."""
    if not isinstance(pose, Poses) or len(pose) != 1:
        raise ValueError(f"pose: expected a Poses of length 1, got {type(pose).__name__} of length "
                         f"{len(pose) if isinstance(pose, Poses) else '?'} (use evaluate_many for several)")
    return pose


def stack_poses(poses: Sequence[Poses]) -> Poses:
    """One ``Poses`` of all ``poses`` in order (each of any length)."""
    if not poses:
        raise ValueError("poses: expected at least one")
    return Poses(np.concatenate([p.base_translation for p in poses]), np.concatenate([p.rotations for p in poses]),
                 np.concatenate([p.angles for p in poses]))


def mirror_joint_index(joint_names: Sequence[str]) -> IntArray:
    """``(J,)`` the index of each joint's mirror (``l_x`` <-> ``r_x``; others are their own)."""
    from pipeline.specs.cage import mirror_joint

    names = list(joint_names)
    out = np.arange(len(names))
    for j, name in enumerate(names):
        other = mirror_joint(name)
        if other not in names:
            raise ValueError(f"joint_names: {name!r} has no mirror joint {other!r}")
        out[j] = names.index(other)
    return out


def mirror_pose(pose: Poses, joint_names: Sequence[str]) -> Poses:
    """The pose mirrored through the sagittal plane ``x -> -x``: left and right joints swap, every rotation
    ``R`` becomes ``M R M`` (quaternion ``(w, x, -y, -z)``), axis angles keep their value (the skeleton mirrors
    each axis as ``-M a``), the base translation's ``x`` is negated. An involution."""
    mm = mirror_joint_index(joint_names)
    rot = ps.mirror_quaternions(pose.rotations[:, mm])
    t = pose.base_translation * np.array([-1.0, 1.0, 1.0])
    return Poses(t, rot, pose.angles[:, mm].copy())


def interpolate_poses(a: Poses, b: Poses, t: ArrayLike) -> Poses:
    """Poses between single poses ``a`` (t = 0) and ``b`` (t = 1): rotations by slerp, angles and the base
    translation linearly; ``t`` a scalar or ``(F,)`` gives ``F`` poses."""
    a, b = single_pose(a), single_pose(b)
    tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
    rot = quat_slerp(a.rotations[0][None], b.rotations[0][None], tt[:, None])
    ang = (1.0 - tt[:, None]) * a.angles + tt[:, None] * b.angles
    base = (1.0 - tt[:, None]) * a.base_translation + tt[:, None] * b.base_translation
    return Poses(base, rot, ang)
