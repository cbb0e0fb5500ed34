"""Catmull-Clark subdivision and exact limit evaluation as sparse operators (Allen et al. 2002, §4.1, §4.3).

The template surface of the paper is the limit surface of a subdivided control cage, and a posed cage must be
turned into a dense surface many times. Everything that depends only on the topology is therefore built once,
as ``scipy.sparse.csr_matrix`` operators from the ``n_points`` control points to the vertices of uniform
refinement level ``L``:

- :meth:`Subdivision.refinement_matrix`: the level-``L`` vertex positions (the composed per-level
  Catmull-Clark masks),
- :meth:`Subdivision.limit_matrix`: where each level-``L`` vertex lands on the limit surface,
- :meth:`Subdivision.tangent_matrices`: the two limit tangents there; their cross product is the normal.

so that a posed cage costs sparse products only. The rules are OpenSubdiv's ``SCHEME_CATMARK`` with
``VTX_BOUNDARY_EDGE_AND_CORNER`` (USD's ``interpolateBoundary = "edgeAndCorner"`` default): boundary edges are
infinitely sharp (cubic B-spline curves), boundary vertices with a single incident face (valence-2 corners)
are interpolated, triangles and other n-gons follow plain Catmull-Clark (``triangleSubdivisionRule =
catmullClark``). No creases, holes or face-varying data.

Limit stencils are those of OpenSubdiv's ``Sdc::Scheme<SCHEME_CATMARK>`` as applied by
``Far::PrimvarRefiner::Limit``: interior position ``(n^2 v + 4 sum e_i + sum f_i) / (n (n + 5))`` with ``e_i``
the edge neighbours and ``f_i`` the face-opposite vertices at level ``L``; the eigenvector tangents of
Halstead, Kass and DeRose 1993 (``sum cos(2 pi i / n) ...``); boundary position ``(e_0 + 4 v + e_1) / 6``
with Biermann et al.'s cross-boundary tangent; corners interpolated with one-sided edge tangents.

Vertex, edge and face order at every level is OpenSubdiv Far's default (``orderVerticesFromFacesFirst =
false``), so outputs compare with ``TopologyRefiner::RefineUniform`` index by index: the first ``V`` vertices
of level ``L + 1`` are the children of the ``V`` vertices of level ``L``, then one vertex per face, then one per
edge (in edge order); child faces come in parent-face order, ``n`` per parent n-gon, child ``j`` at corner
``j``; edges are numbered as Far's ``Vtr::Level`` numbers them (level 0: in order of first appearance while
walking the faces; later: the ``n`` interior edges of each parent face, then two halves per parent edge).
Incident faces and edges of each vertex are kept counter-clockwise in Far's order, which fixes the tangent
frames (tangents match Far's, not only the normals).

Units are those of the control points. Pure numpy/scipy: no files, no USD.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Vertex rules (Far's Sdc::Crease::Rule as it arises without creases).
_SMOOTH, _CREASE, _CORNER = 0, 1, 2

# Refinement grows the vertex count by about 4x per level; this bounds accidental requests
# (OpenSubdiv's own limit is 10 as well).
MAX_LEVEL = 10


@dataclass(frozen=True)
class _Level:
    """The topology of one refinement level, in Far's (Vtr) layout and order.

    Faces are ragged: face ``f`` owns corners ``face_offsets[f]:face_offsets[f + 1]`` of ``face_verts`` and
    ``face_edges`` (edge ``j`` of a face runs from its corner ``j`` to corner ``j + 1``). Edges have one or
    two faces (``edge_faces[:, 1] == -1`` on the boundary); ``edge_in_face`` is the edge's position in each.
    Each vertex's faces and edges are ordered counter-clockwise, face ``i`` lying between edges ``i`` and
    ``i + 1``; boundary vertices start at their leading boundary edge and end at the trailing one.
    """

    n_verts: int
    face_offsets: IntArray  # (F + 1,)
    face_verts: IntArray  # (FV,)
    face_edges: IntArray  # (FV,)
    edge_verts: IntArray  # (E, 2)
    edge_faces: IntArray  # (E, 2), -1 where absent
    edge_in_face: IntArray  # (E, 2), -1 where absent
    vf_offsets: IntArray  # (V + 1,)
    vert_faces: IntArray  # (sum of vertex-face counts,)
    vert_in_face: IntArray  # the vertex's corner index in each of those faces
    ve_offsets: IntArray  # (V + 1,)
    vert_edges: IntArray  # (sum of vertex-edge counts,)
    vert_in_edge: IntArray  # 0 or 1: which end of each of those edges the vertex is
    vert_rule: NDArray[np.int8]  # (V,) _SMOOTH, _CREASE or _CORNER

    @property
    def n_faces(self) -> int:
        return len(self.face_offsets) - 1

    @property
    def n_edges(self) -> int:
        return len(self.edge_verts)

    @property
    def face_sizes(self) -> IntArray:
        return np.diff(self.face_offsets)

    def quads(self) -> IntArray:
        """(F, 4) int64 face vertices; only valid when every face is a quad."""
        return self.face_verts.reshape(-1, 4)


def _ragged_positions(offsets: IntArray) -> tuple[IntArray, IntArray]:
    """For a ragged layout: the owner of every flat entry and the entry's position within its owner."""
    counts = np.diff(offsets)
    owner = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    return owner, np.arange(offsets[-1], dtype=np.int64) - offsets[owner]


def _base_level(counts: IntArray, indices: IntArray, n_points: int) -> _Level:
    """Level 0 from face-vertex lists, as Vtr's ``Level::completeTopologyFromFaceVertices``; validates."""
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n_faces = len(counts)
    face_edges = np.empty(len(indices), dtype=np.int64)
    edge_id: dict[tuple[int, int], int] = {}
    edge_verts: list[tuple[int, int]] = []
    edge_faces: list[list[int]] = []
    vert_faces: list[list[int]] = [[] for _ in range(n_points)]
    vert_edges: list[list[int]] = [[] for _ in range(n_points)]
    fv_list = indices.tolist()
    for f in range(n_faces):
        lo, hi = int(offsets[f]), int(offsets[f + 1])
        corners = fv_list[lo:hi]
        if len(set(corners)) != len(corners):
            raise ValueError(f"face {f}: a vertex appears twice in {corners} (degenerate edge)")
        for j, v0 in enumerate(corners):
            v1 = corners[(j + 1) % len(corners)]
            key = (v0, v1) if v0 < v1 else (v1, v0)
            e = edge_id.get(key)
            if e is None:
                e = len(edge_verts)
                edge_id[key] = e
                edge_verts.append((v0, v1))
                edge_faces.append([])
                vert_edges[v0].append(e)
                vert_edges[v1].append(e)
            elif len(edge_faces[e]) >= 2:
                raise ValueError(f"face {f}: edge ({v0}, {v1}) already has two faces "
                                 f"({edge_faces[e][0]} and {edge_faces[e][1]}); non-manifold edge")
            elif edge_verts[e][0] == v0:
                raise ValueError(f"face {f}: edge ({v0}, {v1}) runs the same way in face {edge_faces[e][0]}; "
                                 "inconsistent winding (or a non-manifold fold)")
            edge_faces[e].append(f)
            vert_faces[v0].append(f)
            face_edges[lo + j] = e
    unused = [v for v in range(n_points) if not vert_faces[v]]
    if unused:
        raise ValueError(f"point {unused[0]} is used by no face ({len(unused)} unused points); "
                         "isolated points have no subdivision surface")

    fe_list = face_edges.tolist()

    def corner_of(face: int, v: int) -> int:
        lo = int(offsets[face])
        return fv_list[lo:int(offsets[face + 1])].index(v)

    def edge_at(face: int, j: int) -> int:
        lo, hi = int(offsets[face]), int(offsets[face + 1])
        return fe_list[lo + j % (hi - lo)]

    # Orient each vertex's faces and edges counter-clockwise (Vtr's orderVertexFacesAndEdges).
    for v in range(n_points):
        faces, edges = vert_faces[v], vert_edges[v]
        if len(edges) - len(faces) not in (0, 1):
            raise ValueError(f"face {faces[0]}: vertex {v} is non-manifold ({len(faces)} faces, {len(edges)} edges)")
        if len(edges) == len(faces):
            f_start = faces[0]
            fv_start = corner_of(f_start, v)
            e_start = edge_at(f_start, fv_start)
        else:
            e_start = f_start = fv_start = -1
            for e in edges:
                if len(edge_faces[e]) == 1:
                    e_start, f_start = e, edge_faces[e][0]
                    fv_start = corner_of(f_start, v)
                    if e_start == edge_at(f_start, fv_start):
                        break
        ordered_f, ordered_e = [f_start], [e_start]
        e_first = e_start
        ok = True
        while len(ordered_e) < len(edges):
            e_next = edge_at(f_start, fv_start - 1)
            if e_next in (e_start, e_first):
                ok = False
                break
            ordered_e.append(e_next)
            if len(ordered_f) < len(faces):
                ef = edge_faces[e_next]
                if len(ef) == 1:
                    ok = False
                    break
                f_start = ef[1] if ef[0] == f_start else ef[0]
                lo, hi = int(offsets[f_start]), int(offsets[f_start + 1])
                fv_start = fe_list[lo:hi].index(e_next)
                ordered_f.append(f_start)
            e_start = e_next
        if not ok or sorted(ordered_f) != sorted(faces) or sorted(ordered_e) != sorted(edges):
            raise ValueError(f"face {faces[0]}: vertex {v} is non-manifold (its faces do not form one fan)")
        vert_faces[v], vert_edges[v] = ordered_f, ordered_e

    ev = np.array(edge_verts, dtype=np.int64).reshape(-1, 2)
    ef_arr = np.full((len(edge_verts), 2), -1, dtype=np.int64)
    eif = np.full((len(edge_verts), 2), -1, dtype=np.int64)
    for e, faces in enumerate(edge_faces):
        for i, f in enumerate(faces):
            lo, hi = int(offsets[f]), int(offsets[f + 1])
            ef_arr[e, i] = f
            eif[e, i] = fe_list[lo:hi].index(e)
    vf_counts = np.array([len(x) for x in vert_faces], dtype=np.int64)
    ve_counts = np.array([len(x) for x in vert_edges], dtype=np.int64)
    vf = np.array([f for x in vert_faces for f in x], dtype=np.int64)
    ve = np.array([e for x in vert_edges for e in x], dtype=np.int64)
    v_of_vf = np.repeat(np.arange(n_points, dtype=np.int64), vf_counts)
    vif = np.array([corner_of(int(f), int(v)) for f, v in zip(vf, v_of_vf, strict=True)], dtype=np.int64)
    v_of_ve = np.repeat(np.arange(n_points, dtype=np.int64), ve_counts)
    vie = (ev[ve, 1] == v_of_ve).astype(np.int64)
    boundary = ve_counts > vf_counts
    # Edge-and-corner: a boundary vertex with a single face is infinitely sharp.
    rule = np.where(boundary, np.where(vf_counts == 1, _CORNER, _CREASE), _SMOOTH).astype(np.int8)
    return _Level(
        n_verts=n_points, face_offsets=offsets, face_verts=indices.astype(np.int64), face_edges=face_edges,
        edge_verts=ev, edge_faces=ef_arr, edge_in_face=eif,
        vf_offsets=np.concatenate([[0], np.cumsum(vf_counts)]).astype(np.int64), vert_faces=vf, vert_in_face=vif,
        ve_offsets=np.concatenate([[0], np.cumsum(ve_counts)]).astype(np.int64), vert_edges=ve, vert_in_edge=vie,
        vert_rule=rule,
    )


def _refine_topology(p: _Level) -> _Level:
    """The next level's topology, as Vtr's ``QuadRefinement`` builds it (uniform, vertex children first)."""
    nv, nf, ne = p.n_verts, p.n_faces, p.n_edges
    n_corners = len(p.face_verts)
    off, fv, fe, ev = p.face_offsets, p.face_verts, p.face_edges, p.edge_verts
    sizes = p.face_sizes
    v_face, v_edge = nv, nv + nf  # first child vertex of faces, of edges

    # Per parent corner c (face f, corner j): child face c sits at corner j.
    face_of, j = _ragged_positions(off)
    n = sizes[face_of]
    prev = off[face_of] + (j - 1) % n
    nxt = off[face_of] + (j + 1) % n
    quad = n == 4
    # A quad's children keep its orientation (vertex child at the same corner); other faces start at it.
    rot = np.where(quad, j, 0)
    slots = (np.arange(4)[None, :] + rot[:, None]) % 4
    rows = np.arange(n_corners)[:, None]

    child_fv = np.empty((n_corners, 4), dtype=np.int64)
    child_fv[rows, slots] = np.stack([fv, v_edge + fe, v_face + face_of, v_edge + fe[prev]], axis=1)

    e_next, e_prev = fe, fe[prev]
    half_next = n_corners + 2 * e_next + (ev[e_next, 0] != fv)
    half_prev = n_corners + 2 * e_prev + (ev[e_prev, 0] != fv)
    child_fe = np.empty((n_corners, 4), dtype=np.int64)
    child_fe[rows, slots] = np.stack([half_next, np.arange(n_corners), prev, half_prev], axis=1)

    # Child edges: one interior edge per parent corner (face centre -> edge point of edge j), then
    # two halves per parent edge (edge point -> vertex child of each end).
    ev_inner = np.stack([v_face + face_of, v_edge + fe], axis=1)
    e_idx = np.repeat(np.arange(ne, dtype=np.int64), 2)
    ev_half = np.stack([v_edge + e_idx, ev.reshape(-1)], axis=1)
    child_ev = np.concatenate([ev_inner, ev_half])

    j_next = (j + 1) % n
    ef_inner = np.stack([np.arange(n_corners), nxt], axis=1)
    eif_inner = np.stack([np.where(quad, j_next, 1), np.where(quad, (j_next + 2) % 4, 2)], axis=1)
    ef_half = np.full((ne, 2, 2), -1, dtype=np.int64)
    eif_half = np.full((ne, 2, 2), -1, dtype=np.int64)
    for i in range(2):
        pf = p.edge_faces[:, i]
        has = pf >= 0
        pf_ok = np.where(has, pf, 0)
        eif = np.where(has, p.edge_in_face[:, i], 0)
        nn = sizes[pf_ok]
        start = fv[off[pf_ok] + eif]  # the face walks this edge from `start`
        for k in range(2):
            child_of_edge = (start != ev[:, k]).astype(np.int64)
            child_face = off[pf_ok] + (eif + child_of_edge) % nn
            local = np.where(nn == 4, eif, np.where(child_of_edge == 1, 3, 0))
            ef_half[:, k, i] = np.where(has, child_face, -1)
            eif_half[:, k, i] = np.where(has, local, -1)
    child_ef = np.concatenate([ef_inner, ef_half.reshape(-1, 2)])
    child_eif = np.concatenate([eif_inner, eif_half.reshape(-1, 2)])

    # Vertex faces and edges, group by group in child vertex order: vertex children, face, edge children.
    pvf_face = p.vert_faces
    vf_vert = off[pvf_face] + p.vert_in_face
    vif_vert = np.where(sizes[pvf_face] == 4, p.vert_in_face, 0)
    ve_vert = n_corners + 2 * p.vert_edges + p.vert_in_edge
    vie_vert = np.ones_like(ve_vert)

    vf_face = np.arange(n_corners, dtype=np.int64)
    vif_face = np.where(quad, (j + 2) % 4, 2)
    ve_face = prev  # the leading edge of child face j is the interior edge of corner j - 1
    vie_face = np.zeros_like(ve_face)

    has1 = p.edge_faces[:, 1] >= 0
    vf_e = np.full((ne, 4), -1, dtype=np.int64)
    vif_e = np.full((ne, 4), -1, dtype=np.int64)
    inner_e = np.full((ne, 2), -1, dtype=np.int64)
    for i in range(2):
        pf = np.where(p.edge_faces[:, i] >= 0, p.edge_faces[:, i], 0)
        eif = np.where(p.edge_faces[:, i] >= 0, p.edge_in_face[:, i], 0)
        nn = sizes[pf]
        c0, c1 = eif, (eif + 1) % nn
        q = nn == 4
        vf_e[:, 2 * i] = off[pf] + c1
        vif_e[:, 2 * i] = np.where(q, c0, 3)
        vf_e[:, 2 * i + 1] = off[pf] + c0
        vif_e[:, 2 * i + 1] = np.where(q, c1, 1)
        inner_e[:, i] = off[pf] + eif
    vf_e[~has1, 2:] = -1
    vif_e[~has1, 2:] = -1
    # Edge points: [half, inner edge of face 0, other half, inner edge of face 1], the first half chosen by
    # the edge's direction in its first face, so the fan runs counter-clockwise.
    f0 = p.edge_faces[:, 0]
    walks_forward = fv[off[f0] + p.edge_in_face[:, 0]] == ev[:, 0]
    half0 = n_corners + 2 * np.arange(ne, dtype=np.int64)
    first = np.where(walks_forward, half0 + 1, half0)
    second = np.where(walks_forward, half0, half0 + 1)
    ve_e = np.stack([first, inner_e[:, 0], second, np.where(has1, inner_e[:, 1], -1)], axis=1)
    vie_e = np.stack([np.zeros(ne), np.ones(ne), np.zeros(ne), np.ones(ne)], axis=1).astype(np.int64)
    mask_f = vf_e >= 0
    mask_e = ve_e >= 0

    vf_counts = np.concatenate([np.diff(p.vf_offsets), sizes, mask_f.sum(axis=1)])
    ve_counts = np.concatenate([np.diff(p.ve_offsets), sizes, mask_e.sum(axis=1)])
    rule = np.concatenate([p.vert_rule, np.full(nf, _SMOOTH, dtype=np.int8),
                           np.where(has1, _SMOOTH, _CREASE).astype(np.int8)])
    return _Level(
        n_verts=nv + nf + ne,
        face_offsets=4 * np.arange(n_corners + 1, dtype=np.int64),
        face_verts=child_fv.reshape(-1), face_edges=child_fe.reshape(-1),
        edge_verts=child_ev, edge_faces=child_ef, edge_in_face=child_eif,
        vf_offsets=np.concatenate([[0], np.cumsum(vf_counts)]).astype(np.int64),
        vert_faces=np.concatenate([vf_vert, vf_face, vf_e[mask_f]]),
        vert_in_face=np.concatenate([vif_vert, vif_face, vif_e[mask_f]]),
        ve_offsets=np.concatenate([[0], np.cumsum(ve_counts)]).astype(np.int64),
        vert_edges=np.concatenate([ve_vert, ve_face, ve_e[mask_e]]),
        vert_in_edge=np.concatenate([vie_vert, vie_face, vie_e[mask_e]]),
        vert_rule=rule,
    )


def _face_corners(lv: _Level, faces: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """The corners of a list of faces: (position in ``faces`` of each corner, its vertex, the faces' sizes)."""
    counts = lv.face_sizes[faces]
    owner = np.repeat(np.arange(len(faces), dtype=np.int64), counts)
    within = np.arange(counts.sum(), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, lv.face_verts[lv.face_offsets[faces][owner] + within], counts


def _coo(rows: list[IntArray], cols: list[IntArray], vals: list[Array], shape: tuple[int, int]) -> sp.csr_matrix:
    m = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape)
    return m.tocsr()  # sums the duplicates


def _refinement_masks(p: _Level) -> sp.csr_matrix:
    """(V_child, V_parent) Catmull-Clark masks, edge-and-corner boundaries, in Far's child vertex order."""
    nv, nf, ne = p.n_verts, p.n_faces, p.n_edges
    rows: list[IntArray] = []
    cols: list[IntArray] = []
    vals: list[Array] = []
    face_of, _ = _ragged_positions(p.face_offsets)
    inv_size = 1.0 / p.face_sizes

    # Face points: the centroid.
    rows.append(nv + face_of)
    cols.append(p.face_verts)
    vals.append(inv_size[face_of])

    # Edge points: midpoint on the (sharp) boundary, else (v0 + v1 + c0 + c1) / 4 with face centroids c.
    interior = p.edge_faces[:, 1] >= 0
    e = np.arange(ne, dtype=np.int64)
    w_end = np.where(interior, 0.25, 0.5)
    for k in range(2):
        rows.append(nv + nf + e)
        cols.append(p.edge_verts[:, k])
        vals.append(w_end)
    for i in range(2):
        ei = e[interior]
        owner, verts, counts = _face_corners(p, p.edge_faces[ei, i])
        rows.append(nv + nf + ei[owner])
        cols.append(verts)
        vals.append(0.25 / counts[owner])

    # Vertex points.
    v = np.arange(nv, dtype=np.int64)
    n_f = np.diff(p.vf_offsets)
    other = p.edge_verts[p.vert_edges, 1 - p.vert_in_edge]  # far end of each incident edge
    owner_e, _ = _ragged_positions(p.ve_offsets)
    owner_f, _ = _ragged_positions(p.vf_offsets)
    smooth = p.vert_rule == _SMOOTH
    crease = p.vert_rule == _CREASE
    corner_rule = p.vert_rule == _CORNER
    nn = n_f.astype(np.float64)
    # Smooth: (n - 2)/n v + 1/n^2 sum(neighbours) + 1/n^2 sum(face centroids).
    rows.append(v[smooth])
    cols.append(v[smooth])
    vals.append((nn[smooth] - 2.0) / nn[smooth])
    sel = smooth[owner_e]
    rows.append(owner_e[sel])
    cols.append(other[sel])
    vals.append(1.0 / (nn[owner_e[sel]] ** 2))
    sel = np.flatnonzero(smooth[owner_f])
    owner, verts, counts = _face_corners(p, p.vert_faces[sel])
    centre_of = owner_f[sel][owner]
    rows.append(centre_of)
    cols.append(verts)
    vals.append(1.0 / (nn[centre_of] ** 2 * counts[owner]))
    # Crease (boundary): 3/4 v + 1/8 of the two boundary neighbours (first and last incident edge).
    rows.append(v[crease])
    cols.append(v[crease])
    vals.append(np.full(crease.sum(), 0.75))
    for pick in (p.ve_offsets[:-1], p.ve_offsets[1:] - 1):
        rows.append(v[crease])
        cols.append(other[pick[crease]])
        vals.append(np.full(crease.sum(), 0.125))
    # Corner: interpolated.
    rows.append(v[corner_rule])
    cols.append(v[corner_rule])
    vals.append(np.ones(corner_rule.sum()))
    return _coo(rows, cols, vals, (nv + nf + ne, nv))


def _smooth_tangent_weights(n: int) -> tuple[Array, Array]:
    """Edge and face weights of tan1 at an interior vertex of valence n (Sdc catmarkScheme.h)."""
    if n == 4:
        return np.array([4.0, 0.0, -4.0, 0.0]), np.array([1.0, -1.0, -1.0, 1.0])
    theta = 2.0 * math.pi / n
    lam = 5.0 / 16.0 + (math.cos(theta) + math.cos(0.5 * theta) * math.sqrt(2.0 * (9.0 + math.cos(theta)))) / 16.0
    i = np.arange(n)
    ci, ci1 = np.cos(i * theta), np.cos((i + 1) * theta)
    return 4.0 * ci, (ci + ci1) / (4.0 * lam - 1.0)


def _crease_tangent_weights(n_faces: int) -> tuple[float, Array, Array]:
    """Vertex, edge (n_faces + 1) and face (n_faces) weights of the cross-boundary tangent (tan2)."""
    n_edges = n_faces + 1
    we, wf = np.zeros(n_edges), np.zeros(n_faces)
    if n_faces == 2:  # the regular boundary: the uniform B-spline cross tangent
        we[:3] = [-1.0 / 6.0, 4.0 / 6.0, -1.0 / 6.0]
        wf[:2] = 1.0 / 6.0
        return -4.0 / 6.0, we, wf
    # Biermann, Levin, Zorin 2000 (OpenSubdiv's irregular crease tangent).
    k = float(n_faces)
    theta = math.pi / k
    cos_t, sin_t = math.cos(theta), math.sin(theta)
    denom = 1.0 / (k * (3.0 + cos_t))
    r = (cos_t + 1.0) / sin_t
    we[0] = we[-1] = -r * (1.0 + 2.0 * cos_t) * denom
    wf[0] = sin_t * denom
    for i in range(1, n_faces):
        si, si1 = math.sin(i * theta), math.sin((i + 1) * theta)
        we[i] = 4.0 * si * denom
        wf[i] = (si + si1) * denom
    return 4.0 * r * (cos_t - 1.0) * denom, we, wf


def _limit_masks(lv: _Level) -> tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
    """(V, V) limit position, tan1 and tan2 stencils at the vertices of ``lv`` (``Far::PrimvarRefiner::Limit``)."""
    nv = lv.n_verts
    n_f = np.diff(lv.vf_offsets)
    n_e = np.diff(lv.ve_offsets)
    other = lv.edge_verts[lv.vert_edges, 1 - lv.vert_in_edge]
    sizes = lv.face_sizes
    f = lv.vert_faces
    opposite = lv.face_verts[lv.face_offsets[f] + (lv.vert_in_face + 2) % sizes[f]]
    out: list[tuple[list[IntArray], list[IntArray], list[Array]]] = [([], [], []) for _ in range(3)]

    def add(which: int, r: IntArray, c: IntArray, w: Array) -> None:
        out[which][0].append(r.reshape(-1))
        out[which][1].append(c.reshape(-1))
        out[which][2].append(np.broadcast_to(w, r.shape).reshape(-1).astype(np.float64))

    groups = np.stack([lv.vert_rule.astype(np.int64), n_f, n_e], axis=1)
    for rule, nfc, nec in np.unique(groups, axis=0):
        verts = np.flatnonzero((groups == (rule, nfc, nec)).all(axis=1))
        col = verts[:, None]
        e_nb = other[lv.ve_offsets[verts][:, None] + np.arange(nec)]  # (m, nec)
        f_nb = opposite[lv.vf_offsets[verts][:, None] + np.arange(nfc)]  # (m, nfc)
        if rule == _SMOOTH and nfc != 2:
            n = int(nfc)
            if n == 4:
                wv, we, wf = 4.0 / 9.0, 1.0 / 9.0, 1.0 / 36.0
            else:
                wf = 1.0 / (n * (n + 5.0))
                we = 4.0 * wf
                wv = 1.0 - n * (we + wf)
            add(0, col, col, np.array(wv))
            add(0, np.repeat(col, n, 1), e_nb, np.array(we))
            add(0, np.repeat(col, n, 1), f_nb, np.array(wf))
            t_e, t_f = _smooth_tangent_weights(n)
            # tan2 is tan1 rotated by one sector.
            for which, (ae, af) in ((1, (t_e, t_f)), (2, (np.roll(t_e, 1), np.roll(t_f, 1)))):
                add(which, np.repeat(col, n, 1), e_nb, ae[None, :])
                add(which, np.repeat(col, n, 1), f_nb, af[None, :])
        elif rule == _CREASE:
            add(0, col, col, np.array(2.0 / 3.0))
            add(0, np.repeat(col, 2, 1), e_nb[:, [0, -1]], np.array(1.0 / 6.0))
            add(1, np.repeat(col, 2, 1), e_nb[:, [0, -1]], np.array([[0.5, -0.5]]))
            wv, we, wf = _crease_tangent_weights(int(nfc))
            add(2, col, col, np.array(wv))
            add(2, np.repeat(col, int(nec), 1), e_nb, we[None, :])
            add(2, np.repeat(col, int(nfc), 1), f_nb, wf[None, :])
        else:  # corner (and a two-face interior vertex, as OpenSubdiv treats it)
            add(0, col, col, np.array(1.0))
            for which, k in ((1, 0), (2, 1)):
                add(which, col, col, np.array(-1.0))
                add(which, col, e_nb[:, [k]], np.array(1.0))
    return tuple(_coo(r, c, w, (nv, nv)) for r, c, w in out)  # type: ignore[return-value]


@dataclass(frozen=True)
class _PatchEvaluator:
    """The stacked limit operators of one level as dense blocks, one per patch, for repeated evaluation.

    A patch is a quad (a control face of an all-quad cage, else a level-1 face) with its ``(s + 1)^2`` grid of
    level-``L`` vertices. The rows of the position and tangent operators for those vertices only involve the
    ``K`` control points of the patch's neighbourhood, so each patch's operators are a small dense matrix and
    an evaluation is a few batched matrix products (BLAS) on cache-sized blocks instead of a sparse product
    over the whole mesh, followed by per-vertex normalisation. Patches are grouped by ``K``.
    """

    n_verts: int
    rows: int  # R = (s + 1)^2 grid vertices per patch
    groups: tuple[tuple[int, int, IntArray, Array, Array], ...]  # (lo, hi, support (m, K), pos (m, R, K),
    #                                                                tangents (m, K, 2R)) for patches lo:hi
    take_pos: IntArray  # (N,) each vertex's first row in the flattened (patches * R) position buffer
    take_tan: IntArray  # (6, N) its tan1 x, y, z and tan2 x, y, z in the flattened tangent buffer

    @classmethod
    def build(cls, grids: IntArray, pos: sp.csr_matrix, tan1: sp.csr_matrix, tan2: sp.csr_matrix) -> _PatchEvaluator:
        n = pos.shape[0]
        n_patch = len(grids)
        cells = grids.reshape(n_patch, -1)
        r = cells.shape[1]
        stacked = sp.vstack([pos, tan1, tan2], format="csr")
        rows = (cells[:, None, :] + n * np.arange(3)[None, :, None]).reshape(-1)  # (patch, quantity, vertex)
        sub = stacked[rows]
        blocks: dict[int, list[tuple[int, IntArray, Array]]] = {}
        for b in range(n_patch):
            block = sub[b * 3 * r:(b + 1) * 3 * r]
            support = np.unique(block.indices)
            dense = block[:, support].toarray()  # (3R, K)
            blocks.setdefault(len(support), []).append((b, support.astype(np.int64), dense))
        groups = []
        order: list[int] = []
        lo = 0
        for k in sorted(blocks):
            members = blocks[k]
            hi = lo + len(members)
            support = np.stack([m[1] for m in members])
            w = np.stack([m[2] for m in members])
            groups.append((lo, hi, support, np.ascontiguousarray(w[:, :r]),
                           np.ascontiguousarray(w[:, r:].transpose(0, 2, 1))))
            order.extend(m[0] for m in members)
            lo = hi
        _, first = np.unique(cells[order].reshape(-1), return_index=True)
        if len(first) != n:
            raise AssertionError("patch grids do not cover every vertex")  # a topology bug, not bad input
        patch, row = np.divmod(first, r)
        base = patch * (6 * r) + row
        take_tan = np.stack([base + c * 2 * r + t * r for t in range(2) for c in range(3)])
        return cls(n_verts=n, rows=r, groups=tuple(groups), take_pos=first, take_tan=take_tan)

    def __call__(self, points: Array) -> tuple[Array, Array]:
        """(positions (N, 3), unit normals (N, 3)) for control points (n_points, 3)."""
        n_patch = self.groups[-1][1]
        pos_buf = np.empty((n_patch, self.rows, 3))
        tan_buf = np.empty((n_patch, 3, 2 * self.rows))  # per patch: coordinate, then tan1 rows, tan2 rows
        for lo, hi, support, w_pos, w_tan in self.groups:
            x = points[support]  # (m, K, 3)
            np.matmul(w_pos, x, out=pos_buf[lo:hi])
            np.matmul(x.transpose(0, 2, 1), w_tan, out=tan_buf[lo:hi])
        positions = np.take(pos_buf.reshape(-1, 3), self.take_pos, axis=0)
        # The cross product on contiguous per-coordinate arrays: strided (N, 3) columns are several times slower.
        ax, ay, az, bx, by, bz = (np.take(tan_buf.reshape(-1), idx) for idx in self.take_tan)
        nx = ay * bz
        nx -= az * by
        ny = az * bx
        ny -= ax * bz
        nz = ax * by
        nz -= ay * bx
        inv = nx * nx
        inv += ny * ny
        inv += nz * nz
        np.sqrt(inv, out=inv)
        normals = np.empty((self.n_verts, 3))
        with np.errstate(divide="ignore", invalid="ignore"):  # a degenerate surface gives 0 * inf = NaN, as documented
            np.divide(1.0, inv, out=inv)
            np.multiply(nx, inv, out=normals[:, 0])
            np.multiply(ny, inv, out=normals[:, 1])
            np.multiply(nz, inv, out=normals[:, 2])
        return positions, normals


def _frozen(a: IntArray) -> IntArray:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


class Subdivision:
    """Catmull-Clark subdivision operators for one control-cage topology (edge-and-corner boundaries).

    Parameters
    ----------
    face_vertex_counts : (F0,) int; vertices per face, each >= 3 (USD ``faceVertexCounts``).
    face_vertex_indices : (sum(counts),) int; 0-based point indices, faces wound consistently
        (USD ``faceVertexIndices``).
    n_points : int; number of control points; every point must be used by a face.

    Raises ``ValueError`` naming the face for bad indices, a repeated vertex in a face, an edge with more than
    two faces or the same direction in two faces, a non-manifold vertex, and naming the point for unused points.

    Levels: ``level >= 1`` for any cage; ``level == 0`` (the cage itself) only when every face is a quad,
    because the limit stencils and the ``(F, 4)`` face arrays need quads. After the first level every face is
    a quad. Operators are built lazily and cached per level; posing a cage then costs a few matrix products.
    """

    def __init__(self, face_vertex_counts: ArrayLike, face_vertex_indices: ArrayLike, n_points: int) -> None:
        counts = np.asarray(face_vertex_counts)
        indices = np.asarray(face_vertex_indices)
        if counts.ndim != 1 or counts.size == 0 or not np.issubdtype(counts.dtype, np.integer):
            raise ValueError(f"face_vertex_counts: expected a non-empty 1-D integer array, got shape {counts.shape} "
                             f"dtype {counts.dtype}")
        if indices.ndim != 1 or not np.issubdtype(indices.dtype, np.integer):
            raise ValueError(f"face_vertex_indices: expected a 1-D integer array, got shape {indices.shape} "
                             f"dtype {indices.dtype}")
        if int(n_points) != n_points or n_points <= 0:
            raise ValueError(f"n_points: expected a positive integer, got {n_points!r}")
        n_points = int(n_points)
        small = np.flatnonzero(counts < 3)
        if small.size:
            raise ValueError(f"face {small[0]}: face_vertex_counts is {counts[small[0]]}, a face needs at least 3")
        if indices.size != counts.sum():
            raise ValueError(f"face_vertex_indices: expected sum(face_vertex_counts) = {counts.sum()} entries, "
                             f"got {indices.size}")
        bad = np.flatnonzero((indices < 0) | (indices >= n_points))
        if bad.size:
            face = int(np.searchsorted(np.cumsum(counts), bad[0], side="right"))
            raise ValueError(f"face {face}: vertex index {indices[bad[0]]} is outside [0, {n_points})")
        self.n_points = n_points
        self.face_vertex_counts = counts.astype(np.int64)
        self.face_vertex_indices = indices.astype(np.int64)
        self._levels: list[_Level] = [_base_level(self.face_vertex_counts, self.face_vertex_indices, n_points)]
        self._steps: list[sp.csr_matrix] = []  # _steps[k]: level k -> level k + 1
        self._refine: dict[int, sp.csr_matrix] = {}
        self._limit: dict[int, tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]] = {}
        self._evaluators: dict[int, _PatchEvaluator] = {}
        self._faces: dict[int, IntArray] = {}
        self._face_grids: dict[int, IntArray] = {}
        self._tile_orders: dict[int, IntArray] = {}

    # -- topology -----------------------------------------------------------------------------------------

    @property
    def all_quads(self) -> bool:
        """Whether every control face is a quad."""
        return bool((self.face_vertex_counts == 4).all())

    def _check_level(self, level: int) -> int:
        if isinstance(level, bool) or int(level) != level or not 0 <= level <= MAX_LEVEL:
            raise ValueError(f"level: expected an integer in [0, {MAX_LEVEL}], got {level!r}")
        level = int(level)
        if level == 0 and not self.all_quads:
            raise ValueError("level: 0 needs an all-quad cage (this one has other n-gons); use level >= 1")
        return level

    def _level(self, level: int) -> _Level:
        while len(self._levels) <= level:
            parent = self._levels[-1]
            self._steps.append(_refinement_masks(parent))
            self._levels.append(_refine_topology(parent))
        return self._levels[level]

    def vertex_count(self, level: int) -> int:
        """Number of vertices at ``level``."""
        return self._level(self._check_level(level)).n_verts

    def faces(self, level: int) -> IntArray:
        """(F_L, 4) int64 vertex indices of the level-``level`` quads, wound as the cage, in Far's order.

        Read-only (shared with later calls).
        """
        level = self._check_level(level)
        if level not in self._faces:
            self._faces[level] = _frozen(self._level(level).quads())
        return self._faces[level]

    def _grids(self, base: int, level: int) -> IntArray:
        """(F_base, 2^(L-base) + 1, 2^(L-base) + 1): level-``L`` vertices on the grid of each level-``base`` quad."""
        cells = np.arange(self._level(base).n_faces, dtype=np.int64)[:, None, None]  # face ids at level k
        for k in range(base, level):
            first_child = self._level(k).face_offsets[cells]
            side = cells.shape[1]
            nxt = np.empty((len(cells), 2 * side, 2 * side), dtype=np.int64)
            # A quad's child j covers its corner-j quadrant with the parent's orientation.
            nxt[:, 0::2, 0::2] = first_child
            nxt[:, 1::2, 0::2] = first_child + 1
            nxt[:, 1::2, 1::2] = first_child + 2
            nxt[:, 0::2, 1::2] = first_child + 3
            cells = nxt
        quads = self._level(level).quads()[cells]  # (F_base, s, s, 4)
        s = cells.shape[1]
        grid = np.empty((len(cells), s + 1, s + 1), dtype=np.int64)
        grid[:, :-1, :-1] = quads[..., 0]
        grid[:, 1:, :-1] = quads[..., 1]
        grid[:, 1:, 1:] = quads[..., 2]
        grid[:, :-1, 1:] = quads[..., 3]
        return grid

    def face_grids(self, level: int) -> IntArray:
        """(F0, 2^L + 1, 2^L + 1) int64: level-``L`` vertex indices covering each control quad, on a grid.

        ``grid[f, i, j]`` is the vertex at parameter ``(u, v) = (i, j) / 2^L`` of control face ``f``, with
        ``u`` running from the face's corner 0 to corner 1 and ``v`` from corner 0 to corner 3 (OpenSubdiv's
        ptex parameterisation of a quad), so ``grid[f, 0, 0]``, ``grid[f, -1, 0]``, ``grid[f, -1, -1]`` and
        ``grid[f, 0, -1]`` are the children of the face's corners 0, 1, 2, 3. This is the layout of a
        displacement tile: deterministic, and neighbouring faces' grids share the vertices of their common
        edge. Only quad control faces have a grid: raises ``ValueError`` naming the first other face
        (its level-1 quads would be the tiles). Read-only (shared with later calls).
        """
        if not self.all_quads:
            f = int(np.flatnonzero(self.face_vertex_counts != 4)[0])
            raise ValueError(f"face {f}: face_grids needs quad control faces, this face has "
                             f"{self.face_vertex_counts[f]} vertices")
        level = self._check_level(level)
        if level not in self._face_grids:
            self._face_grids[level] = _frozen(self._grids(0, level))
        return self._face_grids[level]

    def tile_order(self, level: int) -> IntArray:
        """(N_L,) int64: every level-``L`` vertex once, tile after tile (control face after control face, row
        after row within a face's :meth:`face_grids`), each at its first appearance. A spatially coherent order
        of the samples, in which rays cast from them traverse a BVH faster. Read-only (shared with later calls).
        """
        level = self._check_level(level)
        if level not in self._tile_orders:
            flat = self.face_grids(level).ravel()
            _, first = np.unique(flat, return_index=True)
            self._tile_orders[level] = _frozen(flat[np.sort(first)])
        return self._tile_orders[level]

    # -- operators ----------------------------------------------------------------------------------------

    def refinement_matrix(self, level: int) -> sp.csr_matrix:
        """(N_L, n_points) CSR: control points -> level-``L`` vertex positions (each row sums to 1)."""
        level = self._check_level(level)
        if level not in self._refine:
            m = sp.identity(self.n_points, format="csr", dtype=np.float64)
            self._level(level)
            for k in range(level):
                m = (self._steps[k] @ m).tocsr()
            m.sort_indices()
            self._refine[level] = m
        return self._refine[level]

    def _limit_ops(self, level: int) -> tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
        level = self._check_level(level)
        if level not in self._limit:
            r = self.refinement_matrix(level)
            ops = []
            for m in _limit_masks(self._level(level)):
                c = (m @ r).tocsr()
                c.eliminate_zeros()
                c.sort_indices()
                ops.append(c)
            self._limit[level] = (ops[0], ops[1], ops[2])
        return self._limit[level]

    def limit_matrix(self, level: int) -> sp.csr_matrix:
        """(N_L, n_points) CSR: control points -> limit-surface position of each level-``L`` vertex."""
        return self._limit_ops(level)[0]

    def tangent_matrices(self, level: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """Two (N_L, n_points) CSR: control points -> Far's limit tangents ``tan1``, ``tan2`` at each vertex.

        Units: those of the points per unit of the (scaled) local parameter; only directions and the
        normal ``tan1 x tan2`` are meaningful. For a boundary vertex ``tan1`` runs along the boundary and
        ``tan2`` into the surface; at a corner they run along its two edges.
        """
        ops = self._limit_ops(level)
        return ops[1], ops[2]

    # -- evaluation ---------------------------------------------------------------------------------------

    def _points(self, points: ArrayLike) -> Array:
        p = np.asarray(points, dtype=np.float64)
        if p.shape != (self.n_points, 3):
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {p.shape}")
        return p

    def refine(self, points: ArrayLike, level: int) -> tuple[Array, IntArray]:
        """Uniform refinement: ``(points_L (N_L, 3) float64, faces_L (F_L, 4) int64)``, in the points' units."""
        p = self._points(points)
        return self.refinement_matrix(level) @ p, self.faces(level)

    def limit(self, points: ArrayLike, level: int) -> tuple[Array, Array, IntArray]:
        """Limit surface at the level-``L`` vertices.

        Returns ``(positions (N_L, 3) float64, normals (N_L, 3) float64 unit, faces_L (F_L, 4) int64)``;
        positions are ``limit_matrix(level) @ points`` in the points' units, normals ``tan1 x tan2`` normalised
        (``tangent_matrices``), which points to the side from which the faces wind counter-clockwise (outwards
        for an outward-wound closed cage), as OpenSubdiv's limit normals; NaN where the limit surface is
        degenerate (zero tangent cross product, e.g. coincident control points). The operators are applied as
        dense per-patch blocks (same values to rounding), which is several times faster than the sparse products.
        """
        p = self._points(points)
        level = self._check_level(level)
        positions, normals = self._limit_eval(p, level)
        return positions, normals, self.faces(level)

    def _limit_eval(self, p: Array, level: int) -> tuple[Array, Array]:
        if level not in self._evaluators:
            # Patches: the control quads, or the level-1 quads of a cage with other n-gons.
            grids = self._grids(0, level) if self.all_quads else self._grids(1, level)
            self._evaluators[level] = _PatchEvaluator.build(grids, *self._limit_ops(level))
        return self._evaluators[level](p)
