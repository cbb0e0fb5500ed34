"""Fair hole filling of a displacement field by the discrete thin-plate objective (Allen et al. 2002, §4.2, eq. 4).

A displacement map is a scalar per vertex of the level-``L`` surface; rays that found no valid scan surface
leave holes (NaN). The holes are filled over the whole level-``L`` mesh as one manifold, so a hole that spans
control-face borders or an extraordinary vertex is filled in one piece, by minimising eq. 4::

    E(d) = sum_j  lambda_j (d_j - dhat_j)^2  +  (1 - lambda_j) [L d]_j^2

``dhat`` is the measured displacement, ``L`` the discrete Laplacian below, and ``lambda_j`` is 0 inside a
hole and ramps towards 1 over the ``ramp_rings`` rings of samples around it (``lambda = r / (ramp_rings + 1)``
at graph distance ``r`` from the nearest hole sample: 0.25, 0.5, 0.75 for the paper's "three pixels"), and
is 1 beyond. Samples near a hole's edge are thus faired as well as kept near their measured value (the paper:
they are "typically unreliable"), and samples further away (beyond one more ring) keep their measured value
exactly.

The Laplacian. The uniform ("umbrella") graph Laplacian of the level-``L`` quad mesh ``faces_L``:
``[L d]_i = mean(d_j over the edge neighbours j of i) - d_i``, with no cotangent weights. The level-``L`` mesh is
a uniform refinement, so edge lengths vary smoothly and the umbrella is what the paper's pixel-grid thin plate
becomes on this manifold: on a regular grid it is the 5-point stencil and reproduces fields linear in the grid
parameters exactly. On the mesh boundary (an open cage), each boundary vertex's missing neighbour is a ghost
extrapolated linearly across the boundary (``ghost = 2 d_i - d_inner``), which turns the umbrella into half the
second difference along the boundary, ``((d_prev + d_next) / 2 - d_i) / 2``, and makes it vanish at a corner (a
boundary vertex with one face), which therefore has no row. Linear fields stay in the null space right up
to the boundary; the boundary acts as a free edge of the plate (no curvature across it), so a hole on the
boundary continues the field's slope there but not its curvature.

The solve. The minimiser satisfies ``(Lambda + L^T W L) d = Lambda dhat`` with ``Lambda = diag(lambda)``,
``W = diag(1 - lambda)``. Only rows with ``lambda < 1`` carry weight, so the system couples just the holes,
their ramps and one more ring; every other sample has the trivial equation ``d_j = dhat_j`` and is copied. The
reduced matrix is symmetric positive definite when every hole's component holds measured data (a null vector
would be supported on the holes and annihilated by every weighted row; the umbrella's maximum principle rules
that out inside, and the ramp rows around each hole pin it down along the boundary; tests/test_thinplate.py
fills random patterns of up to 99.9 % holes) and is factorised with SuperLU in symmetric mode with a
minimum-degree ordering of ``A^T + A``: a direct solve is exact to rounding, needs no tolerance or iteration
count, and the bi-Laplacian's condition number (~``D^4`` for a hole ``D`` samples across) makes unpreconditioned
CG slow while scipy has no incomplete Cholesky to precondition it. The Laplacian is built once per mesh; the
factorisation depends on the hole pattern and is kept for the most recent one, so refilling the same holes
(another field, or a refit with unchanged coverage) costs one triangular solve. A connected component with no
measured sample at all has nothing to interpolate: its samples are set to 0 (the template surface).

Units: those of the displacements (metres in posable). Pure numpy/scipy: no files, no USD.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

RAMP_RINGS = 3
"""The paper's ramp width: lambda rises from 0 to 1 over three samples around each hole (§4.2)."""


def _edges(faces: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Unique undirected edges ``(E, 2)`` (smaller index first) and the number of faces using each."""
    a = faces.ravel()
    b = np.roll(faces, -1, axis=1).ravel()
    if (a == b).any():
        f = int(np.flatnonzero((a == b).reshape(faces.shape).any(axis=1))[0])
        raise ValueError(f"faces_L: face {f} repeats a vertex ({faces[f].tolist()})")
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    edges, counts = np.unique(pairs, axis=0, return_counts=True)
    return edges, counts


class ThinPlate:
    """Thin-plate hole filling (eq. 4) on one level-``L`` mesh topology; build once, fill every scan.

    Parameters
    ----------
    faces_L : (F, k) int, vertex indices of the level-``L`` faces (quads from
        :meth:`pipeline.core.subdivision.Subdivision.faces`; any fixed ``k >= 3`` works), consistently wound.
    n_vertices : int, number of samples ``N`` (vertices not used by any face are allowed and are kept as given,
        or set to 0 if they are holes).
    ramp_rings : int >= 0, width of the lambda ramp in rings of samples (:data:`RAMP_RINGS`).

    Raises ``ValueError`` for indices outside ``[0, N)``, a face repeating a vertex, an edge with more than two
    faces, or a boundary vertex with other than two boundary edges (a non-manifold vertex).
    """

    def __init__(self, faces_L: ArrayLike, n_vertices: int, ramp_rings: int = RAMP_RINGS) -> None:
        faces = np.asarray(faces_L)
        if faces.ndim != 2 or faces.shape[1] < 3 or faces.shape[0] == 0 or not np.issubdtype(faces.dtype, np.integer):
            raise ValueError(f"faces_L: expected a non-empty (F, k>=3) integer array, got shape {faces.shape} "
                             f"dtype {faces.dtype}")
        if isinstance(n_vertices, bool) or int(n_vertices) != n_vertices or n_vertices <= 0:
            raise ValueError(f"n_vertices: expected a positive integer, got {n_vertices!r}")
        if isinstance(ramp_rings, bool) or int(ramp_rings) != ramp_rings or ramp_rings < 0:
            raise ValueError(f"ramp_rings: expected an integer >= 0, got {ramp_rings!r}")
        n = int(n_vertices)
        faces = faces.astype(np.int64)
        if faces.min() < 0 or faces.max() >= n:
            raise ValueError(f"faces_L: vertex index outside [0, {n}) (min {faces.min()}, max {faces.max()})")
        edges, face_count = _edges(faces)
        if (face_count > 2).any():
            e = edges[np.flatnonzero(face_count > 2)[0]]
            raise ValueError(f"faces_L: edge ({e[0]}, {e[1]}) has more than two faces (non-manifold)")
        self.n_vertices = n
        self.ramp_rings = int(ramp_rings)

        def symmetric(pairs: NDArray[np.int64]) -> sp.csr_matrix:
            rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
            cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
            return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))

        adjacency = symmetric(edges)
        boundary = symmetric(edges[face_count == 1])
        degree = np.asarray(adjacency.sum(axis=1)).ravel()
        boundary_degree = np.asarray(boundary.sum(axis=1)).ravel()
        faces_at = np.bincount(faces.ravel(), minlength=n)
        bad = np.flatnonzero((boundary_degree != 0) & (boundary_degree != 2))
        if bad.size:
            raise ValueError(f"faces_L: vertex {bad[0]} has {int(boundary_degree[bad[0]])} boundary edges "
                             "(a non-manifold vertex); expected 0 or 2")

        interior = (boundary_degree == 0) & (degree > 0)
        # Corners (one face) have a zero ghost-umbrella, hence no row (module docstring).
        on_boundary = (boundary_degree == 2) & (faces_at >= 2)
        # Interior rows: the mean of all edge neighbours minus self; boundary rows: a quarter of each of the two
        # boundary neighbours minus half of self (the ghost umbrella).
        interior_weight = np.where(interior, 1.0 / np.maximum(degree, 1.0), 0.0)
        neighbours = sp.diags(interior_weight) @ adjacency + sp.diags(np.where(on_boundary, 0.25, 0.0)) @ boundary
        diagonal = np.where(interior, -1.0, np.where(on_boundary, -0.5, 0.0))
        laplacian = (neighbours + sp.diags(diagonal)).tocsr()
        laplacian.eliminate_zeros()
        laplacian.sort_indices()
        self.laplacian: sp.csr_matrix = laplacian
        """(N, N) CSR: the umbrella Laplacian with ghost-vertex boundary rows (zero rows at corners)."""
        self._adjacency = adjacency.astype(bool).tocsr()
        self._has_row = np.diff(laplacian.indptr) > 0
        _, self._component = csgraph.connected_components(adjacency, directed=False)
        self._cached_holes: NDArray[np.bool_] | None = None
        self._cached: tuple[NDArray[np.int64], Array, spla.SuperLU | None] | None = None
        self.factorizations = 0
        """How many factorisations :meth:`fill` has computed (the rest reused the cached one)."""

    def ring_distance(self, holes: ArrayLike) -> NDArray[np.int64]:
        """(N,) int64 graph distance in edges from each sample to the nearest hole sample, counted up to
        ``ramp_rings + 1``; 0 in holes, ``ramp_rings + 1`` for every sample at least that far (or with no holes).

        ``holes`` : (N,) bool.
        """
        hole = self._holes(holes)
        far = self.ramp_rings + 1
        ring = np.full(self.n_vertices, far, dtype=np.int64)
        ring[hole] = 0
        reached = hole.copy()
        front = hole
        for r in range(1, far):
            if not front.any():
                break
            front = (self._adjacency @ front) & ~reached
            ring[front] = r
            reached |= front
        return ring

    def weights(self, holes: ArrayLike) -> Array:
        """(N,) float64 lambda of eq. 4: 0 in holes, ``r / (ramp_rings + 1)`` at ring ``r``, 1 beyond."""
        return self.ring_distance(holes) / float(self.ramp_rings + 1)

    def _holes(self, holes: ArrayLike) -> NDArray[np.bool_]:
        h = np.asarray(holes)
        if h.shape != (self.n_vertices,) or h.dtype != np.bool_:
            raise ValueError(f"holes: expected ({self.n_vertices},) bool, got shape {h.shape} dtype {h.dtype}")
        return h

    def fill(self, displacement: ArrayLike) -> tuple[Array, Array]:
        """Fill the holes of one displacement field by minimising eq. 4.

        Parameters
        ----------
        displacement : (N,) float, metres along the normal; NaN marks a hole. Infinite values are rejected.

        Returns
        -------
        filled : (N,) float64, finite everywhere: holes filled, the ramp faired, every sample more than
            ``ramp_rings + 1`` rings from a hole bit-identical to its input (the ring just outside the ramp is
            coupled to the ramp's smoothness rows and moves slightly).
        lam : (N,) float64, the lambda used (:meth:`weights`); 0 on a component without measured samples,
            which is set to 0.
        """
        d = np.asarray(displacement, dtype=np.float64)
        if d.shape != (self.n_vertices,):
            raise ValueError(f"displacement: expected shape ({self.n_vertices},), got {d.shape}")
        if np.isinf(d).any():
            raise ValueError("displacement: infinite values (mark holes with NaN)")
        hole = np.isnan(d)
        lam = self.weights(hole)
        measured = np.where(hole, 0.0, d)
        if not hole.any():
            return measured, lam
        active, weight, lu = self._factor(hole, lam)
        filled = measured.copy()
        if lu is not None:
            filled[active] = lu.solve(weight * measured[active])
        return filled, lam

    def _factor(self, hole: NDArray[np.bool_], lam: Array) -> tuple[NDArray[np.int64], Array, spla.SuperLU | None]:
        """The active samples, their lambda and the factorised reduced system, for one hole pattern (cached)."""
        if self._cached is not None and self._cached_holes is not None and np.array_equal(hole, self._cached_holes):
            return self._cached
        has_data = np.bincount(self._component[~hole], minlength=self._component.max() + 1) > 0
        solvable = has_data[self._component]
        smooth = 1.0 - lam
        rows = np.flatnonzero((smooth > 0) & self._has_row & solvable)
        lr = self.laplacian[rows]
        active = np.union1d(lr.indices, np.flatnonzero(hole & solvable))
        lu = None
        if len(active):
            lra = lr[:, active]
            system = lra.T @ sp.diags(smooth[rows]) @ lra + sp.diags(lam[active])
            lu = spla.splu(system.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options={"SymmetricMode": True})
            self.factorizations += 1
        self._cached_holes = hole.copy()
        self._cached = (active, lam[active], lu)
        return self._cached
