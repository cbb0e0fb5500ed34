"""The virtual subject: MakeHuman's hm08 body, skeleton and skin weights, with body-shape morphs.

Ground truth for the virtual scanner: an artist-made human (MakeHuman/MPFB2 data, CC0; see
``assets_templates/subjects/README.md``) whose shape in any pose :mod:`pipeline.synth.posing`
computes. This module only builds the *rest* subject for a body-shape morph.

Units and axes: metres; +Y up, +Z the subject's front, +X the subject's left (MakeHuman's
axes). The origin is MakeHuman's, near the hips: the soles are at y = -0.82 m, not at 0.

Morphs (``morph`` mappings, each value in [0, 1], default 0.5 = MakeHuman's default human):

- ``gender``: 0 female, 1 male; ``muscle``: 0 minimum, 1 maximum; ``weight``: 0 minimum,
  1 maximum; ``height``: 0 minimum (1.29 m), 1 maximum (2.38 m).

They follow MakeHuman's macro modifiers (``targets/macrodetails/macro.json``) with age fixed at
"young" (25 years) and the default race mix (1/3 african, asian, caucasian). Each variable is
split into the weights of its two or three named levels,

- gender: female ``1 - g``, male ``g``;
- muscle and weight: min ``max(0, 1 - 2x)``, max ``max(0, 2x - 1)``, average ``1 - min - max``;
- height: min ``max(0, 1 - 2h)``, max ``max(0, 2h - 1)``,

and a target's weight is the product of its levels' weights: ``<race>-<gender>-young`` gets
``gender / 3``, ``universal-<gender>-young-<muscle>-<weight>`` gets
``gender * muscle * weight``, ``height/<gender>-young-<muscle>-<weight>-<height>`` gets
``gender * muscle * weight * height``. Every target is mirror-symmetric, so every morph is.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from pipeline.errors import InputError

ASSET = Path(__file__).resolve().parents[2] / "assets_templates" / "subjects" / "makehuman_hm08.npz"
ASSET_FORMAT_VERSION = 1

MORPH_PARAMETERS: tuple[str, ...] = ("gender", "muscle", "weight", "height")
"""Body-shape morph names; each takes a value in [0, 1], 0.5 being MakeHuman's default human."""

N_BODY_VERTS = 13380

_REGIONS: dict[str, tuple[tuple[str, ...], bool]] = {
    # name: (bones, include their descendants); a vertex belongs to the region of its
    # largest-weight bone. Sided regions exist for both "l_" and "r_".
    "{s}_shoulder": (("clavicle.{S}", "shoulder01.{S}"), False),
    "{s}_upperarm": (("upperarm01.{S}", "upperarm02.{S}"), False),
    "{s}_forearm": (("lowerarm01.{S}", "lowerarm02.{S}"), False),
    "{s}_hand": (("wrist.{S}",), True),
    "{s}_arm": (("upperarm01.{S}",), True),
    "{s}_leg": (("pelvis.{S}",), True),
    "torso": (("spine05", "spine04", "spine03", "spine02", "spine01", "breast.L", "breast.R"), False),
    "head": (("neck01",), True),
}


def _region_table() -> dict[str, tuple[tuple[str, ...], bool]]:
    out: dict[str, tuple[tuple[str, ...], bool]] = {}
    for name, (bones, deep) in _REGIONS.items():
        if "{s}" in name:
            for s, side in (("l", "L"), ("r", "R")):
                out[name.format(s=s)] = (tuple(b.format(S=side) for b in bones), deep)
        else:
            out[name] = (bones, deep)
    return out


REGIONS: tuple[str, ...] = tuple(_region_table())
"""Names accepted by :func:`region_vertices`."""


@dataclass(frozen=True, eq=False)
class Subject:
    """One morphed virtual subject at rest (MakeHuman's A-pose). Arrays are read-only.

    Attributes
    ----------
    rest_points : (V, 3) float64, metres; the body's vertices after the morph, V = 13380.
    faces : (F, 4) int64; the body's quads (F = 13378), outward-facing (counter-clockwise seen
        from outside), closed 2-manifold.
    triangles : (2F, 3) int64; the fixed triangulation ``(a, b, c), (a, c, d)`` of each quad
        ``(a, b, c, d)``; triangles ``2i`` and ``2i + 1`` come from quad ``i``.
    bone_names : (B,) MakeHuman ``rig.default`` names (B = 163), parents before children.
    bone_parents : (B,) int64; parent bone index, -1 for the root.
    bone_mirror : (B,) int64; index of the other side's bone (``.L`` <-> ``.R``), self on the midline.
    bone_heads, bone_tails : (B, 3) float64, metres; rest joints, from MakeHuman's joint strategies
        on the morphed mesh (and its joint cubes and helpers).
    weights : scipy.sparse.csr_array (V, B) float64; skin weights, rows sum to 1 (at most 9 bones).
    mirror : (V,) int64; ``mirror[i]`` is the vertex at the mirror image (x -> -x) of vertex ``i``.
    morph : the full morph (every name of :data:`MORPH_PARAMETERS`), read-only mapping.
    muscle_targets : name -> (V, 3) float64, metres; the MakeHuman muscle targets used by the pose
        correctives (``l-upperarm-muscle-incr``, ``l-lowerarm-muscle-incr``,
        ``l-upperarm-shoulder-muscle-incr``, ``torso-muscle-pectoral-incr``), body rows only.
    """

    rest_points: NDArray[np.float64]
    faces: NDArray[np.int64]
    triangles: NDArray[np.int64]
    bone_names: tuple[str, ...]
    bone_parents: NDArray[np.int64]
    bone_mirror: NDArray[np.int64]
    bone_heads: NDArray[np.float64]
    bone_tails: NDArray[np.float64]
    weights: sp.csr_array
    mirror: NDArray[np.int64]
    morph: Mapping[str, float]
    muscle_targets: Mapping[str, NDArray[np.float64]]

    def bone_index(self, name: str) -> int:
        """Index of the bone called ``name``; :class:`KeyError` for an unknown name."""
        return _bone_lookup(self.bone_names)[name]


@functools.cache
def _bone_lookup(names: tuple[str, ...]) -> dict[str, int]:
    return {n: i for i, n in enumerate(names)}


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@functools.cache
def _asset() -> dict[str, np.ndarray]:
    """The converted asset, loaded once (``tools/convert_makehuman.py`` writes it)."""
    if not ASSET.is_file():
        raise InputError(ASSET, "virtual-subject asset missing; run tools/convert_makehuman.py")
    with np.load(ASSET, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    version = int(data["format_version"])
    if version != ASSET_FORMAT_VERSION:
        raise InputError(ASSET, f"format version {version}, expected {ASSET_FORMAT_VERSION}")
    return data


def validated_morph(morph: Mapping[str, float] | None, where: str = "morph") -> dict[str, float]:
    """``morph`` with every name of :data:`MORPH_PARAMETERS` present (missing ones 0.5).

    Raises :class:`~pipeline.errors.InputError` naming ``where.key`` for an unknown name or a
    value that is not a finite number in [0, 1].
    """
    out = dict.fromkeys(MORPH_PARAMETERS, 0.5)
    for key, value in (morph or {}).items():
        if key not in out:
            raise InputError(f"{where}.{key}", f"unknown morph (known: {', '.join(MORPH_PARAMETERS)})")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise InputError(f"{where}.{key}", f"expected a number in [0, 1], got {value!r}")
        if not 0.0 <= value <= 1.0:
            raise InputError(f"{where}.{key}", f"expected a number in [0, 1], got {value!r}")
        out[key] = float(value)
    return out


def parse_morph(text: str) -> dict[str, float]:
    """Parse the CLI form ``"muscle=0.8,weight=0.3"`` into a full, validated morph.

    Whitespace around items is ignored and an empty string is the default morph. Raises
    :class:`~pipeline.errors.InputError` (``where`` = ``morph`` or ``morph.<key>``) for a
    malformed item, a repeated key, an unknown name or a value outside [0, 1].
    """
    values: dict[str, float] = {}
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        key, sep, raw = (s.strip() for s in item.partition("="))
        if not sep or not key:
            raise InputError("morph", f"expected name=value, got {item!r}")
        if key in values:
            raise InputError(f"morph.{key}", "given twice")
        try:
            values[key] = float(raw)
        except ValueError:
            raise InputError(f"morph.{key}", f"expected a number in [0, 1], got {raw!r}") from None
    return validated_morph(values)


def _level_weights(x: float) -> dict[str, float]:
    """MakeHuman's split of a [0, 1] macro value into min / average / max level weights."""
    lo = max(0.0, 1.0 - 2.0 * x)
    hi = max(0.0, 2.0 * x - 1.0)
    return {"min": lo, "average": 1.0 - lo - hi, "max": hi}


def _morph_offsets(data: dict[str, np.ndarray], morph: Mapping[str, float]) -> np.ndarray:
    """Sum of weighted macro targets, (S, 3) float64 metres over the stored vertices."""
    genders = {"female": 1.0 - morph["gender"], "male": morph["gender"]}
    muscles = _level_weights(morph["muscle"])
    weights = _level_weights(morph["weight"])
    heights = _level_weights(morph["height"])
    coeff: dict[str, float] = {}
    for g, wg in genders.items():
        coeff[f"race-sum/{g}-young"] = wg / 3.0
        for m, wm in muscles.items():
            for w, ww in weights.items():
                coeff[f"universal/{g}-young-{m}muscle-{w}weight"] = wg * wm * ww
                for h in ("min", "max"):
                    coeff[f"height/{g}-young-{m}muscle-{w}weight-{h}height"] = wg * wm * ww * heights[h]
    names = [str(n) for n in data["target_names"]]
    c = np.array([coeff[n] for n in names])  # every stored target has a rule (KeyError otherwise)
    used = np.flatnonzero(c != 0.0)
    offsets = np.einsum("t,tsk->sk", c[used], data["targets"][used].astype(np.float64))
    return offsets * float(data["target_step_m"])


@functools.lru_cache(maxsize=16)
def _load(key: tuple[tuple[str, float], ...]) -> Subject:
    data = _asset()
    morph = dict(key)
    stored = data["points"].astype(np.float64) * float(data["point_step_m"]) + _morph_offsets(data, morph)
    n_bones = len(data["bone_names"])

    def joints(prefix: str) -> np.ndarray:
        j = sp.csr_array((data[f"{prefix}_vals"], (data[f"{prefix}_rows"], data[f"{prefix}_cols"])),
                         shape=(n_bones, len(stored)))
        return j @ stored

    names = tuple(str(n) for n in data["bone_names"])
    lookup = {n: i for i, n in enumerate(names)}
    twin = [n[:-2] + {".L": ".R", ".R": ".L"}[n[-2:]] if n[-2:] in (".L", ".R") else n for n in names]
    faces = data["faces"].astype(np.int64)
    triangles = np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]], axis=1).reshape(-1, 3)
    weights = sp.csr_array((data["weights_data"], data["weights_indices"], data["weights_indptr"]),
                           shape=(N_BODY_VERTS, n_bones))
    step = float(data["target_step_m"])
    muscles = {str(n): _frozen(t[:N_BODY_VERTS].astype(np.float64) * step)
               for n, t in zip(data["muscle_names"], data["muscle_targets"], strict=True)}
    for a in (weights.data, weights.indices, weights.indptr):
        a.setflags(write=False)
    return Subject(
        rest_points=_frozen(stored[:N_BODY_VERTS].copy()),
        faces=_frozen(faces),
        triangles=_frozen(triangles),
        bone_names=names,
        bone_parents=_frozen(data["bone_parents"].astype(np.int64)),
        bone_mirror=_frozen(np.array([lookup[t] for t in twin], dtype=np.int64)),
        bone_heads=_frozen(joints("head")),
        bone_tails=_frozen(joints("tail")),
        weights=weights,
        mirror=_frozen(data["mirror"][:N_BODY_VERTS].astype(np.int64)),
        morph=MappingProxyType(morph),
        muscle_targets=MappingProxyType(muscles),
    )


def load_subject(morph: Mapping[str, float] | None = None) -> Subject:
    """The rest subject for ``morph`` (missing names 0.5), cached: the same morph gives the same object.

    Raises :class:`~pipeline.errors.InputError` (``morph.<key>``) for an unknown morph name or
    a value outside [0, 1], and for a missing or outdated asset file.
    """
    full = validated_morph(morph)
    return _load(tuple((k, full[k]) for k in MORPH_PARAMETERS))


def body_height(subject: Subject) -> float:
    """Standing height of the rest subject, metres: top of the head to the soles (y extent)."""
    y = subject.rest_points[:, 1]
    return float(y.max() - y.min())


def dominant_bones(subject: Subject) -> NDArray[np.int64]:
    """(V,) int64: each vertex's largest-weight bone (the first one on ties)."""
    return _dominant(subject)


@functools.lru_cache(maxsize=16)
def _dominant(subject: Subject) -> NDArray[np.int64]:
    return _frozen(np.asarray(subject.weights.argmax(axis=1)).ravel().astype(np.int64))


def region_vertices(subject: Subject, region: str) -> NDArray[np.int64]:
    """Sorted vertex indices (K,) int64 of a named body region (one of :data:`REGIONS`).

    A vertex belongs to the region of its largest-weight bone: ``{l,r}_shoulder`` (clavicle and
    scapula), ``{l,r}_upperarm``, ``{l,r}_forearm``, ``{l,r}_hand`` (wrist and fingers),
    ``{l,r}_arm`` (upper arm to fingertips), ``{l,r}_leg`` (hip to toes), ``torso`` (pelvis to
    chest, spine05..spine01 and the breasts) and ``head`` (neck up). Raises
    :class:`~pipeline.errors.InputError` for an unknown name.
    """
    table = _region_table()
    if region not in table:
        raise InputError(f"region.{region}", f"unknown region (known: {', '.join(REGIONS)})")
    bones, deep = table[region]
    selected = {subject.bone_index(b) for b in bones}
    if deep:
        for i, parent in enumerate(subject.bone_parents):  # parents come first
            if parent in selected:
                selected.add(i)
    return np.flatnonzero(np.isin(dominant_bones(subject), sorted(selected))).astype(np.int64)
