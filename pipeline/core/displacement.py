"""Displacements of a scan along the template's limit normals (Allen et al. 2002, §4.1-§4.3, Fig. 4).

A displaced subdivision surface records, at each level-``L`` sample of the template's limit surface, the
signed distance along the limit normal to the scanned surface. :func:`cast_displacements` finds it by casting
two rays from each sample, along ``+n`` and ``-n``, and keeping the nearer valid hit: ``d > 0`` means the scan
lies outside the template (in the direction of the normal), ``d < 0`` inside. A sample is a hole (NaN) when
neither ray gives a valid hit. Only each ray's *first* hit is considered; a hit is invalid when

* it lies farther than ``max_distance``: near creases and holes of the scan, rays pass through a gap and hit
  an unrelated surface far away, and rays from a template that is too far from the scan cross each other
  (Fig. 4(b)); the paper rejects large displacements as holes (§4.3),
* the scan triangle faces away from the template (``scan normal . template normal <= min_facing_cosine``):
  the ray came out of the body through the far side, or reached the inside of a surface through a hole.

A first hit that is invalid is not looked past: what lies behind it is occluded from the sample.

:func:`default_max_distance` gives the default threshold from the local size of the cage, so that one
fraction suits a finger and a torso alike.

Units: metres (those of the inputs). Pure numpy: no files, no USD.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.core.raycast import RayCaster
from pipeline.core.raykernels import minus_reach, nearer_valid_hits
from pipeline.core.subdivision import Subdivision

Array = NDArray[np.float64]

DEFAULT_MAX_DISTANCE_FRACTION = 0.5
""":func:`default_max_distance` in units of the mean control-face edge length. Rays from a limit surface start
crossing at about its radius of curvature, which on a limb cage of 6-8 points per ring is one to 1.5 edge
lengths; half an edge keeps well inside that and still covers a refitted template's typical 1-2 cm gap. A tighter
cut only turns measured samples into holes and raises the filled error (docs/design.md, "Refit"; docs/results.md)."""


def cast_displacements(
    origins: ArrayLike,
    normals: ArrayLike,
    scan_vertices: ArrayLike | None,
    scan_triangles: ArrayLike | None,
    max_distance: ArrayLike,
    *,
    min_facing_cosine: float = 0.0,
    caster: RayCaster | None = None,
    order: ArrayLike | None = None,
) -> tuple[Array, NDArray[np.int64]]:
    """Signed distances from template samples to the scan along their normals (§4.1, Fig. 4(a)).

    Parameters
    ----------
    origins : (N, 3) float, metres; the samples on the template's limit surface.
    normals : (N, 3) float; the limit normals there, normalised here. A sample whose normal is zero or not
        finite (a degenerate limit surface) is a hole.
    scan_vertices, scan_triangles : (V, 3) float metres and (T, 3) int, the scan mesh, wound so that its
        normals point outwards as the template's do; ``None`` when ``caster`` is given.
    max_distance : float or (N,) float > 0, metres; hits farther away are holes (:func:`default_max_distance`).
    min_facing_cosine : float in [-1, 1); a hit is valid only where the scan triangle's unit normal dotted
        with the template normal exceeds it (0: the scan must face the same half-space).
    caster : a :class:`~pipeline.core.raycast.RayCaster` of the scan, to reuse its BVH across calls instead
        of passing the mesh. Without one, a non-robust caster is built (``RayCaster(robust=False)``: a ray that
        slips through a shared edge costs one sample of a field that is hole-filled anyway).
    order : (N,) int, a permutation of the samples: the order the rays go to Embree in (the answer keeps the
        samples' order). Rays that start near each other visit the same BVH nodes, so a coherent order runs
        faster: :meth:`~pipeline.core.subdivision.Subdivision.tile_order` (the atlas's tiles one after another) keeps
        them together, unlike the level-``L`` vertex order, whose new face and edge points of each level come after
        all the old ones.

    Returns
    -------
    d : (N,) float64, metres along the unit normal, positive outside the template; NaN for a hole.
    triangle : (N,) int64, the scan triangle hit; -1 for a hole.
    """
    o = np.asarray(origins, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins: expected shape (N, 3), got {o.shape}")
    if n.shape != o.shape:
        raise ValueError(f"normals: expected the shape of origins {o.shape}, got {n.shape}")
    if not np.isfinite(o).all():
        raise ValueError("origins: must be finite")
    limit = np.broadcast_to(np.asarray(max_distance, dtype=np.float64), (len(o),))
    if not (limit > 0).all():
        raise ValueError("max_distance: must be > 0 (and not NaN) for every sample")
    if not -1.0 <= min_facing_cosine < 1.0:
        raise ValueError(f"min_facing_cosine: expected a value in [-1, 1), got {min_facing_cosine!r}")
    if caster is None:
        if scan_vertices is None or scan_triangles is None:
            raise ValueError("scan_vertices and scan_triangles are required when no caster is given")
        caster = RayCaster(scan_vertices, scan_triangles, robust=False)
    elif scan_vertices is not None or scan_triangles is not None:
        raise ValueError("give either the scan mesh (scan_vertices, scan_triangles) or a caster, not both")

    length = np.sqrt(np.einsum("ij,ij->i", n, n))
    castable = np.isfinite(length) & (length > 0)
    if castable.all():  # the usual case: no masked copies
        unit = n / length[:, None]
    else:
        unit = np.zeros_like(n)
        unit[castable] = n[castable] / length[castable, None]
    if order is None:
        rays = np.flatnonzero(castable)
    else:
        sequence = np.asarray(order, dtype=np.int64)
        if (sequence.shape != (len(o),) or (len(o) and (sequence.min() < 0 or sequence.max() >= len(o)))
                or not (np.bincount(sequence, minlength=len(o)) == 1).all()):
            raise ValueError(f"order: expected a permutation of the {len(o)} samples")
        rays = sequence[castable[sequence]]
    d = np.full(len(o), np.nan)
    triangle = np.full(len(o), -1, dtype=np.int64)
    if not len(rays):
        return d, triangle

    # The samples are not on the scan, so no self-hit offset is needed: a scan passing through a sample
    # gives t ~ 0 in both directions, which is the right answer.
    if order is None and len(rays) == len(o):  # every sample castable, in order: no gathered copies
        o_rays, unit_rays, limit_rays = np.ascontiguousarray(o), unit, np.ascontiguousarray(limit)
    else:
        # np.take: faster than fancy indexing for (N, 3) rows.
        o_rays, unit_rays, limit_rays = np.take(o, rays, axis=0), np.take(unit, rays, axis=0), np.take(limit, rays)
    t_plus, tri_plus = caster.first_hits(o_rays, unit_rays, t_max=limit_rays)
    reach = minus_reach(t_plus, tri_plus, unit_rays, caster.face_normals, limit_rays, min_facing_cosine)
    t_minus, tri_minus = caster.first_hits(o_rays, -unit_rays, t_max=reach)
    d[rays], triangle[rays] = nearer_valid_hits(t_plus, tri_plus, t_minus, tri_minus, unit_rays, caster.face_normals,
                                                limit_rays, min_facing_cosine)
    return d, triangle


def default_max_distance(
    subdivision: Subdivision,
    cage_points: ArrayLike,
    level: int,
    fraction: float = DEFAULT_MAX_DISTANCE_FRACTION,
) -> Array:
    """Per-sample maximum displacement: ``fraction`` times the local control-face edge length (§4.3).

    Each control face's size is the mean length of its edges (in ``cage_points``, e.g. the posed cage). A
    level-``L`` sample takes the mean size over the control faces that its level-``L`` faces descend from, so
    the threshold is continuous across face borders (a border sample averages its two faces).

    Parameters
    ----------
    subdivision : the cage's :class:`~pipeline.core.subdivision.Subdivision`.
    cage_points : (P, 3) float, metres.
    level : the sample level ``L`` (as for ``subdivision.limit``).
    fraction : float > 0 (:data:`DEFAULT_MAX_DISTANCE_FRACTION`).

    Returns
    -------
    (N_L,) float64 metres, for :func:`cast_displacements`.
    """
    if not fraction > 0:
        raise ValueError(f"fraction: expected a value > 0, got {fraction!r}")
    p = np.asarray(cage_points, dtype=np.float64)
    if p.shape != (subdivision.n_points, 3):
        raise ValueError(f"cage_points: expected shape ({subdivision.n_points}, 3), got {p.shape}")
    counts = subdivision.face_vertex_counts
    indices = subdivision.face_vertex_indices
    offsets = np.concatenate([[0], np.cumsum(counts)])
    owner = np.repeat(np.arange(len(counts)), counts)
    following = indices.copy()
    following[:-1] = indices[1:]
    following[offsets[1:] - 1] = indices[offsets[:-1]]  # each face's last corner closes on its first
    edge = np.linalg.norm(p[following] - p[indices], axis=1)
    size = np.bincount(owner, weights=edge) / counts

    faces = subdivision.faces(level)
    # Level-L faces come in parent-face order: one per quad at level 0, n * 4^(L-1) per n-gon below it.
    children = np.ones_like(counts) if level == 0 else counts * 4 ** (level - 1)
    parent = np.repeat(np.arange(len(counts)), children)
    n_samples = subdivision.vertex_count(level)
    corner_size = np.repeat(size[parent], faces.shape[1])
    total = np.bincount(faces.ravel(), weights=corner_size, minlength=n_samples)
    uses = np.bincount(faces.ravel(), minlength=n_samples)
    return fraction * total / uses


MIRROR = np.array([-1.0, 1.0, 1.0])
"""The sagittal mirror ``x -> -x`` as a diagonal (as :data:`pipeline.core.cage.MIRROR`)."""


def combine_offsets(
    offsets: ArrayLike,
    measured: ArrayLike,
    fallback: ArrayLike,
    point_mirror: ArrayLike | None = None,
    min_count: int = 1,
) -> tuple[Array, NDArray[np.int64]]:
    """Robust per-vertex combination of the examples' offsets for the refit (§4.3): the median where measured.

    Parameters
    ----------
    offsets : (E, N, 3) float; for each example ``e`` and control vertex ``i``, the vector from the template's
        limit point to the hole-filled displaced surface, brought into the bind pose (metres).
    measured : (E, N) bool; whether example ``e``'s ray at vertex ``i`` hit the scan (a filled value is not data).
    fallback : (N, 3) float; what a vertex takes when fewer than ``min_count`` examples measured it (the template
        stage passes zeros: the vertex keeps its limit point).
    point_mirror : (N,) int or None; the mirror image of each vertex under ``x -> -x``. With it, each vertex
        pools its own measurements with the mirrored measurements of its mirror vertex, so the result is exactly
        mirror-symmetric (``out[m[i]] = out[i] * (-1, 1, 1)``; ``x = 0`` on the plane) and a side that few
        examples saw borrows from the other.
    min_count : int >= 1; the fewest pooled measurements a vertex's median may rest on.

    Returns
    -------
    combined : (N, 3) float64, the coordinate-wise median over the pooled measurements, or the fallback
        (symmetrised with the mirror) where there are fewer than ``min_count``.
    counts : (N,) int64, how many pooled measurements each vertex has.
    """
    off = np.asarray(offsets, dtype=np.float64)
    seen = np.asarray(measured, dtype=bool)
    fb = np.asarray(fallback, dtype=np.float64)
    if off.ndim != 3 or off.shape[2] != 3 or seen.shape != off.shape[:2] or fb.shape != off.shape[1:]:
        raise ValueError(f"offsets (E, N, 3), measured (E, N), fallback (N, 3): got {off.shape}, {seen.shape}, "
                         f"{fb.shape}")
    n = off.shape[1]
    if isinstance(min_count, bool) or int(min_count) != min_count or min_count < 1:
        raise ValueError(f"min_count: expected an integer >= 1, got {min_count!r}")
    if point_mirror is not None:
        mirror = np.asarray(point_mirror, dtype=np.int64)
        if mirror.shape != (n,) or mirror.min() < 0 or mirror.max() >= n or (mirror[mirror] != np.arange(n)).any():
            raise ValueError("point_mirror: expected an involution of shape (N,)")
        off = np.concatenate([off, off[:, mirror] * MIRROR])
        seen = np.concatenate([seen, seen[:, mirror]])
        fb = 0.5 * (fb + fb[mirror] * MIRROR)
    with np.errstate(invalid="ignore"):
        values = np.where(seen[:, :, None], off, np.nan)
        counts = seen.sum(axis=0)
        some = counts >= min_count
        combined = np.where(some[:, None], 0.0, fb)
        if some.any():
            combined[some] = np.nanmedian(values[:, some], axis=0)
    return combined, counts.astype(np.int64)
