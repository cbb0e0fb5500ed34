"""The pose vocabulary people write: the joint angles of the paper's Table 1, in degrees.

A *pose* is a mapping ``name -> degrees`` over :data:`POSE_PARAMETERS`; a missing name is 0,
which is the neutral pose (arms out to the sides, elbows straight, palms down, torso upright:
the paper's reference scan). Every angle is measured from that neutral pose about an axis that is
fixed in the parent segment's neutral frame; the axes are defined once, in
``docs/virtual-session.md`` and in :mod:`pipeline.synth.posing` for the virtual subject.

Sides: ``l_`` is the subject's left (+X), ``r_`` the right. The right side's angles are the
mirror images of the left's: the same number means the mirrored motion (``r_shoulder_flexion =
30`` moves the right arm forward just as ``l_shoulder_flexion = 30`` moves the left).
"""

from __future__ import annotations

from collections.abc import Mapping

ARM_PARAMETERS = ("elbow_bend", "elbow_twist", "wrist_flexion")
SHOULDER_PARAMETERS = (
    "shoulder_flexion",
    "shoulder_abduction",
    "shoulder_rotation",
    "clavicle_elevation",
    "clavicle_protraction",
)
TORSO_PARAMETERS = ("torso_twist", "torso_lateral_flexion", "torso_flexion")

SIDED_PARAMETERS = ARM_PARAMETERS + SHOULDER_PARAMETERS
POSE_PARAMETERS: tuple[str, ...] = (
    tuple(f"l_{p}" for p in SIDED_PARAMETERS)
    + tuple(f"r_{p}" for p in SIDED_PARAMETERS)
    + TORSO_PARAMETERS
)

DATASETS = ("arm", "shoulder", "torso")
"""The paper's three data sets (Table 1). The reference scan is the neutral pose, in no data set."""


def validated_pose(pose: Mapping[str, float], where: str = "pose") -> dict[str, float]:
    """Return ``pose`` with every parameter present (missing ones 0.0), degrees as floats.

    Raises :class:`~pipeline.errors.InputError` naming ``where`` and the key for an unknown
    parameter or a value that is not a finite number.
    """
    import math

    from pipeline.errors import InputError

    out = dict.fromkeys(POSE_PARAMETERS, 0.0)
    for key, value in pose.items():
        if key not in out:
            raise InputError(f"{where}.{key}", f"unknown pose parameter (known: {', '.join(POSE_PARAMETERS)})")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise InputError(f"{where}.{key}", f"expected a finite angle in degrees, got {value!r}")
        out[key] = float(value)
    return out
