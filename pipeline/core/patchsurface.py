"""The Catmull-Clark limit surface of a posed cage, evaluated per patch (eq. 1's ``T(u, q)`` and ``n(u, q)``).

**Fast evaluation** (:class:`PatchSurface`). The level-``L`` vertices are grouped by the faces of a coarser
level ``k`` (1 by default). On a *regular* level-``k`` face (four interior corners of valence 4) Catmull-Clark's
limit is the uniform bicubic B-spline of the face's 4 x 4 neighbourhood of level-``k`` points, so the face's
``(2^(L-k) + 1)^2`` positions and both derivatives are one product with a fixed ``(16, 3 S^2)`` basis matrix:
all regular faces of a level together are one BLAS matrix product per chunk. Irregular faces are split into
their level-``k + 1`` children (B-splines again where regular); the faces left at extraordinary vertices or the
open boundary use their rows of ``Subdivision.limit_matrix``/``tangent_matrices`` as small dense blocks. The
result is checked against ``Subdivision.limit`` when built (1e-9 relative). Normals, the displacement (stored
per group and chunk, pre-multiplied by the blend weights) and ``T + d n`` follow in cache-sized chunks, then one
gather to vertex order (``engine="numpy"``, the reference). The default ``engine="numba"`` does all of it in
one compiled pass over the patches (:mod:`pipeline.core.surfacekernels`): per patch the positions and tangents
separably, the normal, the displacement summed from the examples' rows (zero pose weights skipped) and
``T + d n``, written straight to the vertices the patch owns; the posed cage and the k-NN weights are compiled
too. ``dtype=np.float32`` halves the memory traffic (positions to ~3e-7 m of float64: what USD stores
anyway). docs/posable-body.md has the timings.

Units: metres. Pure numpy/scipy and numba (the compiled kernels, cached on disk after the first call).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import isqrt
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from pipeline.core import surfacekernels as sk
from pipeline.core.subdivision import Subdivision

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_BASE_LEVEL = 1
"""The level whose faces are the patches of :class:`PatchSurface`."""
ENGINES = ("numba", "numpy")
"""How :class:`PatchSurface` evaluates: compiled kernels (:mod:`pipeline.core.surfacekernels`, the default) or
numpy's batched products and element-wise passes (the reference)."""



def _bspline(s: int) -> tuple[Array, Array]:
    """Uniform cubic B-spline basis ``(s + 1, 4)`` at ``t = i / s`` and its derivative in ``t``."""
    t = np.arange(s + 1) / s
    basis = np.stack([(1 - t) ** 3, 3 * t**3 - 6 * t**2 + 4, -3 * t**3 + 3 * t**2 + 3 * t + 1, t**3], axis=1) / 6
    deriv = np.stack([-3 * (1 - t) ** 2, 9 * t**2 - 12 * t, -9 * t**2 + 6 * t + 3, 3 * t**2], axis=1) / 6
    return basis, deriv


def _child_cells(n_faces: int, k: int) -> IntArray:
    """``(F0, 2^k, 2^k)`` the level-``k`` face covering each cell of each control quad (Far's child order: child
    ``j`` of a quad at its corner ``j``, with the parent's orientation)."""
    cells = np.arange(n_faces, dtype=np.int64)[:, None, None]
    for _ in range(k):
        first = 4 * cells
        side = cells.shape[1]
        nxt = np.empty((n_faces, 2 * side, 2 * side), dtype=np.int64)
        nxt[:, 0::2, 0::2] = first
        nxt[:, 1::2, 0::2] = first + 1
        nxt[:, 1::2, 1::2] = first + 2
        nxt[:, 0::2, 1::2] = first + 3
        cells = nxt
    return cells


def _regular_grid(faces: IntArray, n_verts: int, corners: IntArray, subset: IntArray
                  ) -> tuple[NDArray[np.bool_], IntArray]:
    """Which quads of ``subset`` are regular (four interior corners of valence 4) and, for those, the
    ``(n, 4, 4)`` grid of their B-spline control points ``[a, b]`` (``a`` along ``u``: corner 0 -> 1, ``b`` along
    ``v``: 0 -> 3); ``corners (F, 4)`` are each quad's corners in ``(u, v)`` order ``00, 10, 11, 01``."""
    valence = np.bincount(faces.ravel(), minlength=n_verts)
    edge_face: dict[tuple[int, int], int] = {}
    for f, q in enumerate(faces.tolist()):
        for e in range(4):
            edge_face[(q[e], q[(e + 1) % 4])] = f
    boundary = np.zeros(n_verts, dtype=bool)
    for a, b in edge_face:
        if (b, a) not in edge_face:
            boundary[a] = boundary[b] = True
    regular = ((valence[faces[subset]] == 4) & ~boundary[faces[subset]]).all(axis=1)

    def neighbour(a: int, b: int, not_face: int) -> int:
        for key in ((a, b), (b, a)):
            g = edge_face.get(key)
            if g is not None and g != not_face:
                return g
        raise AssertionError("an interior edge has one face")  # excluded by the regularity test

    def far_ends(g: int, a: int, b: int) -> tuple[int, int]:
        """In quad ``g`` holding edge ``a``-``b``: the other neighbour of ``a``, the other neighbour of ``b``."""
        q = faces[g].tolist()
        i, j = q.index(a), q.index(b)
        na = q[(i + 1) % 4] if q[(i + 1) % 4] != b else q[(i - 1) % 4]
        nb = q[(j + 1) % 4] if q[(j + 1) % 4] != a else q[(j - 1) % 4]
        return na, nb

    idx = subset[regular]
    grid = np.empty((len(idx), 4, 4), dtype=np.int64)
    for r, f in enumerate(idx):
        c00, c10, c11, c01 = (int(x) for x in corners[f])
        g = grid[r]
        g[1, 1], g[2, 1], g[2, 2], g[1, 2] = c00, c10, c11, c01
        below = neighbour(c00, c10, f)
        g[1, 0], g[2, 0] = far_ends(below, c00, c10)
        above = neighbour(c01, c11, f)
        g[1, 3], g[2, 3] = far_ends(above, c01, c11)
        g[0, 1], g[0, 2] = far_ends(neighbour(c00, c01, f), c00, c01)
        g[3, 1], g[3, 2] = far_ends(neighbour(c10, c11, f), c10, c11)
        g[0, 0] = far_ends(neighbour(c00, int(g[1, 0]), below), c00, int(g[1, 0]))[1]
        g[3, 0] = far_ends(neighbour(c10, int(g[2, 0]), below), c10, int(g[2, 0]))[1]
        g[0, 3] = far_ends(neighbour(c01, int(g[1, 3]), above), c01, int(g[1, 3]))[1]
        g[3, 3] = far_ends(neighbour(c11, int(g[2, 3]), above), c11, int(g[2, 3]))[1]
    return regular, grid


@dataclass(frozen=True)
class _PatchSet:
    """Patches of one level ``j`` evaluated one way: ``regular`` (B-splines of ``grid (n, 16)``, level-``j``
    vertex ids, with the basis ``kron (16, 3 R)``) or dense (``support (n, K)`` control points, ``weights
    (n, K, 3 R)``); ``rows`` ``R`` samples each; ``first``: the first patch's index in the patch layout."""

    level: int
    rows: int
    regular: bool
    first: int
    count: int
    grid: IntArray | None = None
    kron: Array | None = None
    support: IntArray | None = None
    weights: Array | None = None
    support_count: IntArray | None = None


@dataclass(frozen=True)
class PatchRows:
    """Displacement rows in a :class:`PatchSurface`'s patch layout, per group ``g``: ``group_count[g]`` rows
    (examples) of ``group_stride[g]`` samples each, the patch-layout samples ``columns[g]`` (whole patches),
    starting at ``rows[group_offset[g]]`` (one flat array, the surface's dtype); per patch ``i`` the groups
    that touch it, ``part_ptr[i]:part_ptr[i + 1]`` into ``part_group`` and ``part_col`` (the column of the
    patch's first sample in its group's rows). The displacement is ``base + sum_g w_g @ rows_g`` at
    ``columns[g]`` for pose weights ``w_g (F, group_count[g])``."""

    part_ptr: IntArray
    part_group: IntArray
    part_col: IntArray
    group_offset: IntArray
    group_stride: IntArray
    group_count: IntArray
    rows: Array
    columns: tuple[IntArray, ...]

    @classmethod
    def empty(cls, n_patches: int, dtype: Any) -> PatchRows:
        """No groups."""
        none = np.zeros(0, dtype=np.int64)
        return cls(np.zeros(n_patches + 1, dtype=np.int64), none, none, none, none, none,
                   np.zeros(0, dtype=dtype), ())

    @classmethod
    def build(cls, surface: PatchSurface, touched: Sequence[NDArray[np.bool_]], values: Any, dtype: Any) -> PatchRows:
        """``touched[g] (P,)``: the patches whose samples group ``g`` changes; ``values(g, columns)``: its rows
        ``(E_g, len(columns))`` at those patch-layout samples."""
        first, size = surface.patch_first, surface.patch_rows
        parts, blocks, offsets, strides, counts, columns = [], [], [], [], [], []
        offset = 0
        for g, mask in enumerate(touched):
            patches = np.flatnonzero(mask)
            cols = (np.concatenate([np.arange(first[i], first[i] + size[i]) for i in patches]) if len(patches)
                    else np.zeros(0, dtype=np.int64))
            block = np.ascontiguousarray(values(g, cols), dtype=dtype)
            starts = np.concatenate([[0], np.cumsum(size[patches])[:-1]]).astype(np.int64)
            parts += [(int(i), g, int(c)) for i, c in zip(patches, starts, strict=True)]
            blocks.append(block.ravel())
            offsets.append(offset)
            strides.append(len(cols))
            counts.append(block.shape[0])
            columns.append(cols)
            offset += block.size
        parts.sort(key=lambda t: t[0])  # stable: groups in order within a patch
        patch = np.array([t[0] for t in parts], dtype=np.int64)
        ptr = np.searchsorted(patch, np.arange(len(first) + 1)).astype(np.int64)
        return cls(ptr, np.array([t[1] for t in parts], dtype=np.int64), np.array([t[2] for t in parts],
                                                                                   dtype=np.int64),
                   np.array(offsets, dtype=np.int64), np.array(strides, dtype=np.int64),
                   np.array(counts, dtype=np.int64),
                   np.ascontiguousarray(np.concatenate(blocks) if blocks else np.zeros(0), dtype=dtype),
                   tuple(columns))

    def group(self, g: int) -> Array:
        """``(group_count[g], group_stride[g])`` the rows of group ``g`` (a view)."""
        o = int(self.group_offset[g])
        return self.rows[o:o + int(self.group_count[g]) * int(self.group_stride[g])].reshape(
            int(self.group_count[g]), int(self.group_stride[g]))


class PatchSurface:
    """Limit positions, unit normals and displaced positions at the level-``L`` vertices of a cage, fast.

    Built once per topology and level (see the module docstring). The level-``L`` vertices are grouped into the
    ``(s + 1)^2`` grids (``s = 2^(L - j)``) of faces of level ``j``: starting at ``k = min(base_level, L)``, a
    regular face (four interior corners of valence 4) is a bicubic B-spline patch of its 4 x 4 level-``j``
    neighbourhood, evaluated with a fixed basis matrix (one matrix product for all patches of a level); an
    irregular face is split into its four children at level ``j + 1``, down to ``max_level`` (``k + 1`` by
    default), where the faces still irregular (at an extraordinary vertex or the open boundary) use their rows of
    the limit and tangent operators as small dense blocks. ``dtype``: float64 (to rounding of the sparse
    operators) or float32. ``order``: a sort key per control face, so that a caller can keep faces that share
    data together.

    ``engine`` (:data:`ENGINES`): ``"numba"`` evaluates patch by patch in one compiled pass
    (:mod:`pipeline.core.surfacekernels`, :meth:`run`: positions, tangents, normal and ``T + d n`` of a patch in
    registers and small buffers, each vertex written once by the patch that owns it); ``"numpy"`` is the
    reference: all regular patches of a level in one BLAS product per ``chunk`` patches, then numpy's
    element-wise passes over the chunk and one gather to vertex order. Both agree to rounding (1e-15 m in
    float64). Patches of more than 65 x 65 samples (``L - k > 6``) use numpy.

    The *patch layout* (``M`` samples) lists each patch's grid in turn; :attr:`patch_vertex` ``(M,)`` is the
    vertex at each position, :attr:`take` ``(N,)`` a position of each vertex (the first), :attr:`patch_first`
    and :attr:`patch_rows` ``(P,)`` each patch's first sample and sample count, :attr:`chunks` the numpy
    engine's ``(lo, hi)`` sample ranges. Checked against ``Subdivision.limit`` when built (with its engine).
    """

    def __init__(self, subdivision: Subdivision, level: int, base_level: int = DEFAULT_BASE_LEVEL,
                 dtype: type = np.float64, chunk: int = 40, order: ArrayLike | None = None,
                 max_level: int | None = None, engine: str = "numba") -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine: expected one of {', '.join(ENGINES)}, got {engine!r}")
        self.engine = engine
        sd = subdivision
        if not sd.all_quads:
            raise ValueError("subdivision: PatchSurface needs an all-quad cage")
        L = int(level)
        k = max(0, min(int(base_level), L))
        last = min(L, k + 1 if max_level is None else max(k, int(max_level)))
        self.level, self.base_level, self.dtype, self.chunk = L, k, np.dtype(dtype), max(1, int(chunk))
        self.n_verts = sd.vertex_count(L)
        self.n_points = sd.n_points
        grids = sd.face_grids(L)
        n0 = len(grids)
        key0 = np.zeros(n0) if order is None else np.asarray(order, dtype=np.float64)
        if key0.shape != (n0,):
            raise ValueError(f"order: expected one key per control face ({n0}), got {key0.shape}")
        pos_op, tan1, tan2 = sd.limit_matrix(L), *sd.tangent_matrices(L)
        stacked = sp.vstack([pos_op, tan1, tan2], format="csr")
        sets: list[_PatchSet] = []
        layout: list[IntArray] = []
        self.refine: dict[int, sp.csr_matrix] = {}
        candidates = np.arange(len(sd.faces(k)), dtype=np.int64)
        first = 0
        for j in range(k, last + 1):
            s = 2 ** (L - j)
            size = s + 1
            faces_j = sd.faces(j)
            cells = _child_cells(n0, j)
            sub = np.empty((len(faces_j), size, size), dtype=np.int64)
            for a in range(2**j):
                for b in range(2**j):
                    sub[cells[:, a, b]] = grids[:, a * s:a * s + size, b * s:b * s + size]
            corners = np.stack([sub[:, 0, 0], sub[:, s, 0], sub[:, s, s], sub[:, 0, s]], axis=1)
            if not (np.sort(corners, axis=1) == np.sort(faces_j, axis=1)).all():
                raise AssertionError("level-j faces do not match their level-L grids")  # a topology bug
            regular, grid = _regular_grid(faces_j, sd.vertex_count(j), corners, candidates)
            key = key0[candidates // 4**j]
            reg = np.argsort(key[regular], kind="stable")
            if regular.any():
                basis, deriv = _bspline(s)
                kron = np.concatenate([np.kron(basis, basis), np.kron(deriv, basis), np.kron(basis, deriv)], axis=0)
                faces = candidates[regular][reg]
                sets.append(_PatchSet(j, size * size, True, first, len(faces),
                                      grid=np.ascontiguousarray(grid[reg].reshape(-1, 16)),
                                      kron=np.ascontiguousarray(kron.T, dtype=self.dtype)))
                self.refine[j] = sp.csr_matrix(sd.refinement_matrix(j))
                layout.append(sub[faces].reshape(-1))
                first += len(faces)
            rest = candidates[~regular]
            rest = rest[np.argsort(key[~regular], kind="stable")]
            if len(rest) == 0:
                break
            if j < last:
                candidates = (4 * rest[:, None] + np.arange(4)[None, :]).reshape(-1)
                continue
            rows = sub[rest].reshape(len(rest), -1)
            supports, blocks = [], []
            n = pos_op.shape[0]
            for r in rows:
                block = stacked[np.concatenate([r, r + n, r + 2 * n])]
                support = np.unique(block.indices)
                supports.append(support)
                blocks.append(block[:, support].toarray())  # (3R, K)
            width = max(len(x) for x in supports)
            support_arr = np.zeros((len(rest), width), dtype=np.int64)
            weights = np.zeros((len(rest), width, 3 * size * size), dtype=self.dtype)
            for i, (sup, block) in enumerate(zip(supports, blocks, strict=True)):
                support_arr[i, :len(sup)] = sup
                weights[i, :len(sup)] = block.T
            sets.append(_PatchSet(j, size * size, False, first, len(rest), support=support_arr, weights=weights,
                                  support_count=np.array([len(x) for x in supports], dtype=np.int64)))
            layout.append(rows.reshape(-1))
            first += len(rest)
        self.sets = tuple(sets)
        self.n_patches = first
        self.patch_vertex = np.concatenate(layout)  # (M,)
        _, at = np.unique(self.patch_vertex, return_index=True)
        if len(at) != self.n_verts:
            raise AssertionError("patches do not cover every vertex")
        self.take = at
        self._work = []  # (set, lo, hi patches within the set, sample offset)
        offset = 0
        for ps_ in self.sets:
            for lo in range(0, ps_.count, self.chunk):
                hi = min(lo + self.chunk, ps_.count)
                self._work.append((ps_, lo, hi, offset))
                offset += (hi - lo) * ps_.rows
        self.chunks = [(o, o + (hi - lo) * st.rows) for st, lo, hi, o in self._work]
        self.n_regular = sum(st.count for st in self.sets if st.regular)
        starts = np.cumsum([0] + [st.count * st.rows for st in self.sets])
        self.patch_first = np.concatenate([starts[i] + st.rows * np.arange(st.count, dtype=np.int64)
                                           for i, st in enumerate(self.sets)])  # (P,) each patch's first sample
        self.patch_rows = np.concatenate([np.full(st.count, st.rows, dtype=np.int64) for st in self.sets])
        side = max(isqrt(st.rows) for st in self.sets)
        if self.engine == "numba" and (side > sk.HS or side * side > sk.RS):
            self.engine = "numpy"  # patches larger than the kernels' buffers (2^(L - k) > 64)
        self._kernel = self._kernel_layout()
        self._probe = np.zeros(1, dtype=self.dtype)
        self._empty2 = np.zeros((1, 0), dtype=self.dtype)
        self._empty3 = np.zeros((1, 0, 3), dtype=self.dtype)
        self._no_rows = PatchRows.empty(self.n_patches, self.dtype)
        self._check(sd)

    def _kernel_layout(self) -> dict[str, Any]:
        """The arrays of :func:`pipeline.core.surfacekernels.evaluate_patches` (its docstring): the level points
        (the refinement rows that the B-spline patches read, restricted to those), the patches, the bases."""
        rows, grids, offset = [], [], self.n_points
        for j, r in self.refine.items():
            sets = [st for st in self.sets if st.regular and st.level == j]
            used = np.unique(np.concatenate([st.grid.ravel() for st in sets]))
            rows.append(r[used])
            for st in sets:
                grids.append(offset + np.searchsorted(used, st.grid))
            offset += len(used)
        refine = sp.csr_matrix(sp.vstack(rows, format="csr") if rows else sp.csr_matrix((0, self.n_points)))
        refine.sort_indices()
        kinds, items, sizes = [], [], []
        support_ptr, supports, dense_ptr, dense = [0], [], [0], []
        n_grid = 0
        for st in self.sets:
            side = isqrt(st.rows)
            sizes.append(np.full(st.count, side, dtype=np.int64))
            kinds.append(np.full(st.count, 0 if st.regular else 1, dtype=np.int64))
            if st.regular:
                items.append(n_grid + np.arange(st.count, dtype=np.int64))
                n_grid += st.count
                continue
            items.append(len(support_ptr) - 1 + np.arange(st.count, dtype=np.int64))
            for i in range(st.count):
                k = int(st.support_count[i])
                supports.append(st.support[i, :k])
                support_ptr.append(support_ptr[-1] + k)
                dense.append(st.weights[i, :k].ravel())
                dense_ptr.append(dense_ptr[-1] + dense[-1].size)
        s_max = int(max(np.concatenate(sizes))) if sizes else 1
        bases = np.zeros((s_max + 1, 2, s_max, 4), dtype=self.dtype)
        for side in np.unique(np.concatenate(sizes)) if sizes else ():
            basis, deriv = _bspline(int(side) - 1)
            bases[side, 0, :side], bases[side, 1, :side] = basis, deriv
        dest = np.full(len(self.patch_vertex), -1, dtype=np.int64)
        dest[self.take] = np.arange(self.n_verts)
        box = np.zeros((self.n_patches, 4), dtype=np.int64)  # (a0, a1, b0, b1): the samples a patch owns
        for i, (m0, rows) in enumerate(zip(self.patch_first, self.patch_rows, strict=True)):
            side = isqrt(int(rows))
            own = (dest[m0:m0 + rows] >= 0).reshape(side, side)
            a, b = np.flatnonzero(own.any(axis=1)), np.flatnonzero(own.any(axis=0))
            if len(a):
                box[i] = a[0], a[-1] + 1, b[0], b[-1] + 1

        def cat(parts: list[Array], dtype: Any) -> Array:
            return np.ascontiguousarray(np.concatenate(parts) if parts else np.zeros(0), dtype=dtype)

        return {
            "refine": (np.asarray(refine.indptr, dtype=np.int64), np.asarray(refine.indices, dtype=np.int64),
                       np.asarray(refine.data, dtype=np.float64)),
            "kind": cat(kinds, np.int64), "first": np.ascontiguousarray(self.patch_first, dtype=np.int64),
            "size": cat(sizes, np.int64), "box": box, "item": cat(items, np.int64), "bases": bases,
            "grid": np.ascontiguousarray(np.concatenate(grids) if grids else np.zeros((0, 16)), dtype=np.int64),
            "support_ptr": np.array(support_ptr, dtype=np.int64), "support": cat(supports, np.int64),
            "dense_ptr": np.array(dense_ptr, dtype=np.int64), "dense": cat(dense, self.dtype), "dest": dest,
        }

    def _check(self, sd: Subdivision) -> None:
        rng = np.random.default_rng(0)
        points = rng.standard_normal((self.n_points, 3))
        ref_x, ref_n, _ = sd.limit(points, self.level)
        x, nrm = self.limit(points)
        scale = np.abs(ref_x).max()
        tol = 1e-9 if self.dtype == np.float64 else 1e-4
        if np.abs(x - ref_x).max() > tol * scale or np.nanmax(np.abs(nrm - ref_n)) > 1e3 * tol:
            raise AssertionError("PatchSurface disagrees with Subdivision.limit")  # a bug, not bad input

    def _blocks(self, st: _PatchSet, lo: int, hi: int, points: Array, levels: dict[int, Array]) -> Array:
        """``(3 coordinates, C patches, 3 quantities, R)`` positions, d/du, d/dv of patches ``lo:hi`` of ``st``."""
        c = hi - lo
        if st.regular:
            g = levels[st.level][:, st.grid[lo:hi]].reshape(3 * c, 16)
            return (g @ st.kron).reshape(3, c, 3, st.rows)
        x = np.ascontiguousarray(points[:, st.support[lo:hi]].transpose(1, 0, 2))  # (C, 3, K)
        return np.matmul(x, st.weights[lo:hi]).reshape(c, 3, 3, st.rows).transpose(1, 0, 2, 3)

    def _prepare(self, points: ArrayLike) -> tuple[Array, dict[int, Array]]:
        p = np.asarray(points, dtype=np.float64)
        if p.shape != (self.n_points, 3):
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {p.shape}")
        levels = {j: np.ascontiguousarray((r @ p).T, dtype=self.dtype) for j, r in self.refine.items()}
        return np.ascontiguousarray(p.T, dtype=self.dtype), levels

    def _cages(self, points: ArrayLike) -> Array:
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-2:] != (self.n_points, 3) or p.ndim not in (2, 3):
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {p.shape}")
        return np.ascontiguousarray(p.reshape(-1, self.n_points, 3))

    def run(self, cages: ArrayLike, mode: int, out: Array, normals: Array | None = None,
            base: Array | None = None, rows: PatchRows | None = None, weights: Array | None = None) -> Array:
        """The compiled evaluation (:func:`pipeline.core.surfacekernels.evaluate_patches`) of ``F`` poses into
        ``out (F, N, 3)`` (C-contiguous, the surface's dtype), vertex order.

        ``cages (F, C, 3)``: the control points; ``mode``: one of ``surfacekernels.MODE_*``; ``normals``: the
        ``(F, N, 3)`` unit normals' output of ``MODE_NORMALS``; ``base (1 or F, M)``: the displacement in the
        patch layout (``MODE_DISPLACED``), to which ``rows`` (:class:`PatchRows`) add ``weights (F, G, E)``
        times their rows. Returns ``out``."""
        k = self._kernel
        p = self._cages(cages)
        if out.shape != (len(p), self.n_verts, 3) or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"out: expected a C-contiguous {self.dtype} array of shape {(len(p), self.n_verts, 3)}")
        if normals is None:
            normals = self._empty3
        if base is None:
            base = self._empty2
        if rows is None:
            rows, weights = self._no_rows, self._empty3
        elif weights is None or weights.shape[:2] != (len(p), len(rows.group_count)):
            raise ValueError("weights: expected (F, G, E) pose weights for the rows' groups")
        pts = sk.level_points(p, *k["refine"], self._probe)
        sk.evaluate_patches(out, normals, mode, pts, k["kind"], k["first"], k["size"], k["box"], k["item"],
                            k["bases"], k["grid"], k["support_ptr"], k["support"], k["dense_ptr"], k["dense"],
                            k["dest"], np.ascontiguousarray(base, dtype=self.dtype), rows.part_ptr, rows.part_group,
                            rows.part_col, rows.group_offset, rows.group_stride, rows.group_count, rows.rows,
                            np.ascontiguousarray(weights, dtype=self.dtype))
        return out

    def limit(self, points: ArrayLike) -> tuple[Array, Array]:
        """``(positions (N, 3), unit normals (N, 3))`` of control points ``(C, 3)``, as ``Subdivision.limit``."""
        if self.engine == "numpy":
            return self._limit_numpy(points)
        p = np.asarray(points, dtype=np.float64)
        if p.shape != (self.n_points, 3):
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {p.shape}")
        out = np.empty((1, self.n_verts, 3), dtype=self.dtype)
        nrm = np.empty_like(out)
        self.run(p[None], sk.MODE_NORMALS, out, normals=nrm)
        return out[0].astype(np.float64), nrm[0].astype(np.float64)

    def _limit_numpy(self, points: ArrayLike) -> tuple[Array, Array]:
        p, levels = self._prepare(points)
        pos = np.empty((3, len(self.patch_vertex)), dtype=self.dtype)
        nrm = np.empty_like(pos)
        for st, lo, hi, offset in self._work:
            y = self._blocks(st, lo, hi, p, levels)
            a = slice(offset, offset + (hi - lo) * st.rows)
            pos[:, a] = y[:, :, 0].reshape(3, -1)
            n = np.stack(_cross(y[:, :, 1], y[:, :, 2]))
            with np.errstate(divide="ignore", invalid="ignore"):
                n /= np.sqrt((n * n).sum(axis=0))
            nrm[:, a] = n.reshape(3, -1)
        return pos[:, self.take].T.astype(np.float64), nrm[:, self.take].T.astype(np.float64)

    def _patch_displacement(self, displacement: ArrayLike | None, patch_layout: bool) -> Array | None:
        if displacement is None:
            return None
        d = np.asarray(displacement, dtype=self.dtype)
        n = len(self.patch_vertex) if patch_layout else self.n_verts
        if d.shape != (n,):
            raise ValueError(f"displacement: expected shape ({n},), got {d.shape}")
        return d if patch_layout else d[self.patch_vertex]

    def displaced(self, points: ArrayLike, displacement: ArrayLike | None, patch_layout: bool = False,
                  out: Array | None = None) -> Array:
        """``(N, 3)`` positions ``T + d n`` (eq. 1) for control points ``(C, 3)`` and ``displacement`` metres along
        the unit normal, ``(N,)`` per vertex or ``(M,)`` in the patch layout (``patch_layout=True``); None gives
        the limit surface ``T`` alone, without computing normals. ``out``: an ``(N, 3)`` array to write into."""
        if self.engine == "numpy":
            return self._displaced_numpy(points, displacement, patch_layout, out)
        p = self._cages(points)
        if p.shape[0] != 1 or np.ndim(points) != 2:
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {np.shape(points)}")
        d = self._patch_displacement(displacement, patch_layout)
        direct = out is not None and out.dtype == self.dtype and out.flags.c_contiguous
        result = out[None] if direct else np.empty((1, self.n_verts, 3), dtype=self.dtype)
        if d is None:
            self.run(p, sk.MODE_POSITIONS, result)
        else:
            self.run(p, sk.MODE_DISPLACED, result, base=d[None])
        if out is None:
            return result[0]
        if not direct:
            out[...] = result[0]
        return out

    def _displaced_numpy(self, points: ArrayLike, displacement: ArrayLike | None, patch_layout: bool = False,
                         out: Array | None = None) -> Array:
        p, levels = self._prepare(points)
        work = np.empty((3, len(self.patch_vertex)), dtype=self.dtype)
        d_patch = self._patch_displacement(displacement, patch_layout)
        for st, lo, hi, offset in self._work:
            y = self._blocks(st, lo, hi, p, levels)
            c = hi - lo
            a = slice(offset, offset + c * st.rows)
            o = work[:, a].reshape(3, c, st.rows)
            if d_patch is None:
                o[...] = y[:, :, 0]
                continue
            n = np.empty((3, c, st.rows), dtype=self.dtype)
            du, dv = y[:, :, 1], y[:, :, 2]
            for k, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
                np.multiply(du[i], dv[j], out=n[k])
                n[k] -= du[j] * dv[i]
            t = np.einsum("i...,i...->...", n, n)
            np.sqrt(t, out=t)
            with np.errstate(divide="ignore", invalid="ignore"):
                np.divide(d_patch[a].reshape(c, st.rows), t, out=t)
            np.multiply(n, t, out=o)
            o += y[:, :, 0]
        result = np.empty((self.n_verts, 3), dtype=self.dtype) if out is None else out
        result.T[...] = np.take(work, self.take, axis=1)
        return result


def _cross(a: Array, b: Array) -> tuple[Array, Array, Array]:
    """The cross product of two ``(3, ...)`` coordinate-first arrays, as three arrays."""
    nx = a[1] * b[2]
    nx -= a[2] * b[1]
    ny = a[2] * b[0]
    ny -= a[0] * b[2]
    nz = a[0] * b[1]
    nz -= a[1] * b[0]
    return nx, ny, nz
