"""The posable body (paper §5): the pose-space model of a built asset, evaluated fast.

:mod:`.model` holds :class:`~pipeline.body.model.PosableBody`; :mod:`.data` reads the asset's layers into
arrays, :mod:`.edits` edits the rig (§6), :mod:`.poses` builds, mirrors and blends poses. The limit surface it
evaluates is :class:`pipeline.core.patchsurface.PatchSurface`. The vocabulary below lives here, apart from the
compiled model, so the command line offers it without importing the kernels.
"""

from collections.abc import Mapping

METHODS = ("template", "static", "nearest", "knn", "rbf")
"""The displacement models of :meth:`~pipeline.body.model.PosableBody.evaluate` (see :mod:`pipeline.body.model`)."""
BLENDS = ("delta", "paper")
"""How the data sets' displacements are combined (see :mod:`pipeline.body.model`)."""
BONES: Mapping[str, tuple[str, bool]] = {
    "clavicle": ("shoulder", True),
    "upper_arm": ("elbow", True),
    "forearm": ("wrist", True),
    "hand": ("hand", True),
    "spine": ("abdomen", False),
}
"""Editable bones (``edits={"<bone>_length": metres}``): the joint at the bone's end, whose translation from its
parent is the bone, and whether it is sided (``l_``/``r_``, edited together)."""
