"""Catmull-Clark subdivision and limit operators (pipeline.core.subdivision) against OpenSubdiv 3.5 and analytic truth.

The OpenSubdiv oracle is tests/osd/osd_limit.cpp, built here with g++ against Debian's libosd-dev
(``apt-get install -y libosd-dev``); those tests are skipped, with that reason, where the headers are missing.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import cKDTree

from pipeline.core.subdivision import Subdivision

HARNESS = Path(__file__).parent / "osd" / "osd_limit.cpp"
OSD_HEADER = Path("/usr/include/opensubdiv/far/primvarRefiner.h")
LEVELS = (1, 2, 3, 4, 5)


# -- test meshes: (points (V, 3), face_vertex_counts, face_vertex_indices) ----------------------------------------

Mesh = tuple[np.ndarray, list[int], list[int]]


def _mesh(points, faces) -> Mesh:
    return np.asarray(points, dtype=np.float64), [len(f) for f in faces], [int(i) for f in faces for i in f]


def cube() -> Mesh:
    p = [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]]
    f = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return _mesh(p, f)


def open_grid(nx: int = 4, ny: int = 3) -> Mesh:
    """An open nx x ny quad sheet with a bumpy height: boundary edges, valence-3 boundary and valence-2 corners."""
    p = [[i + 0.1 * j, j, 0.3 * np.sin(i) * np.cos(j)] for j in range(ny + 1) for i in range(nx + 1)]
    w = nx + 1
    f = [[j * w + i, j * w + i + 1, (j + 1) * w + i + 1, (j + 1) * w + i] for j in range(ny) for i in range(nx)]
    return _mesh(p, f)


def pentagonal_prism() -> Mesh:
    """Two pentagons and five quads: n-gons at level 0, valence-5 face points at level 1."""
    n = 5
    p = [[np.cos(2 * np.pi * i / n), np.sin(2 * np.pi * i / n), z] for z in (-1.0, 1.3) for i in range(n)]
    f = [list(range(n - 1, -1, -1)), list(range(n, 2 * n))] + [[i, (i + 1) % n, n + (i + 1) % n, n + i]
                                                                for i in range(n)]
    return _mesh(p, f)


def triangle_fan() -> Mesh:
    """Open disc: six triangles around a valence-6 centre, a ring of valence-5 vertices, quads and triangles out
    to a boundary with valence-3 vertices."""
    p = [[0.0, 0.0, 0.2]]
    p += [[np.cos(a), np.sin(a), 0.0] for a in np.arange(6) * np.pi / 3]
    p += [[2 * np.cos(a), 2 * np.sin(a), 0.3 * np.cos(3 * a)] for a in np.arange(12) * np.pi / 6]

    def r1(i: int) -> int:
        return 1 + i % 6

    def r2(i: int) -> int:
        return 7 + i % 12

    f = []
    for i in range(6):
        f += [[0, r1(i), r1(i + 1)], [r1(i), r2(2 * i), r2(2 * i + 1), r1(i + 1)], [r1(i), r2(2 * i - 1), r2(2 * i)]]
    return _mesh(p, f)


def quad_icosahedron() -> Mesh:
    """An icosahedron split once into quads (valence 5 and 3 extraordinary vertices), randomly perturbed."""
    t = (1 + 5 ** 0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    tris = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
            [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
            [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    pts = [np.array(x, float) for x in v]
    mid: dict[tuple[int, int], int] = {}

    def midpoint(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in mid:
            mid[key] = len(pts)
            pts.append((pts[a] + pts[b]) / 2)
        return mid[key]

    quads = []
    for a, b, c in tris:
        centre = len(pts)
        pts.append((pts[a] + pts[b] + pts[c]) / 3)
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        quads += [[a, ab, centre, ca], [b, bc, centre, ab], [c, ca, centre, bc]]
    rng = np.random.default_rng(7)
    p = np.array(pts)
    p = p / np.linalg.norm(p, axis=1)[:, None] + 0.05 * rng.standard_normal(p.shape)
    return _mesh(p, quads)


def torus(n: int = 8, m: int = 6) -> Mesh:
    p = [[(2 + np.cos(b)) * np.cos(a), (2 + np.cos(b)) * np.sin(a), np.sin(b)]
         for a in 2 * np.pi * np.arange(n) / n for b in 2 * np.pi * np.arange(m) / m]
    f = [[i * m + j, ((i + 1) % n) * m + j, ((i + 1) % n) * m + (j + 1) % m, i * m + (j + 1) % m]
         for i in range(n) for j in range(m)]
    return _mesh(p, f)


def box_surface(nx: int, ny: int, nz: int) -> Mesh:
    """The quad surface of an nx x ny x nz lattice box in [-1, 1]^3, outward wound (eight valence-3 corners)."""
    ids: dict[tuple[int, int, int], int] = {}
    pts: list[list[float]] = []
    dims = (nx, ny, nz)

    def vid(ijk: tuple[int, int, int]) -> int:
        if ijk not in ids:
            ids[ijk] = len(pts)
            pts.append([2 * ijk[k] / dims[k] - 1 for k in range(3)])
        return ids[ijk]

    faces = []
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        for side in (0, 1):
            for u in range(dims[a]):
                for w in range(dims[b]):
                    def corner(uu: int, ww: int, a=a, b=b, c=c, side=side) -> int:
                        t = [0, 0, 0]
                        t[a], t[b], t[c] = uu, ww, side * dims[c]
                        return vid((t[0], t[1], t[2]))
                    q = [corner(u, w), corner(u + 1, w), corner(u + 1, w + 1), corner(u, w + 1)]
                    faces.append(q if side else q[::-1])
    return _mesh(pts, faces)


MESHES = {
    "cube": cube,
    "open_grid": open_grid,
    "pentagonal_prism": pentagonal_prism,
    "triangle_fan": triangle_fan,
    "quad_icosahedron": quad_icosahedron,
    "torus": torus,
}
QUAD_MESHES = ("cube", "open_grid", "quad_icosahedron", "torus")


def _subdivision(mesh: Mesh) -> Subdivision:
    points, counts, indices = mesh
    return Subdivision(counts, indices, len(points))


def _size(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in radians between rows; atan2 keeps full precision near 0."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))


# -- the OpenSubdiv harness ----------------------------------------------------------------------------------------

def _mesh_text(mesh: Mesh) -> str:
    points, counts, indices = mesh
    lines = [f"{len(points)} {len(counts)}"] + [" ".join(f"{x:.17g}" for x in p) for p in points]
    o = 0
    for c in counts:
        lines.append(" ".join(str(i) for i in [c, *indices[o:o + c]]))
        o += c
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="session")
def osd(tmp_path_factory) -> Path:
    if shutil.which("g++") is None:
        pytest.skip("g++ not found; the OpenSubdiv oracle needs it")
    if not OSD_HEADER.exists():
        pytest.skip("OpenSubdiv headers missing: apt-get update && apt-get install -y libosd-dev")
    exe = tmp_path_factory.mktemp("osd") / "osd_limit"
    subprocess.run(["g++", "-O2", "-std=c++14", "-o", str(exe), str(HARNESS), "-losdCPU"], check=True,
                   capture_output=True, text=True)
    return exe


def _run_limit(exe: Path, mesh: Mesh, level: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenSubdiv at ``level``: (V, 15) refined, limit, normal, tan1, tan2 per vertex; (F, 4) faces."""
    out = subprocess.run([str(exe), str(level), "1"], input=_mesh_text(mesh), capture_output=True, text=True,
                         check=True).stdout
    head, _, body = out.partition("\n")
    nv, nf = map(int, head.split())
    lines = body.splitlines()
    verts = np.array(" ".join(line[2:] for line in lines[:nv]).split(), dtype=np.float64).reshape(nv, 15)
    faces = np.array(" ".join(line[2:] for line in lines[nv:nv + nf]).split(), dtype=np.int64).reshape(nf, 4)
    return verts, faces


def _grid_locations(sub: Subdivision, level: int) -> tuple[np.ndarray, np.ndarray]:
    """Each level-``level`` vertex once: its (control face, u, v) from the face grids, and the vertex ids."""
    grids = sub.face_grids(level)
    n_faces, s, _ = grids.shape
    f, i, j = np.meshgrid(np.arange(n_faces), np.arange(s), np.arange(s), indexing="ij")
    vertex, first = np.unique(grids.reshape(-1), return_index=True)
    locations = np.stack([f.reshape(-1)[first], i.reshape(-1)[first] / (s - 1), j.reshape(-1)[first] / (s - 1)], 1)
    return locations, vertex


def _run_ptex(exe: Path, mesh: Mesh, level: int, locations: np.ndarray) -> np.ndarray:
    """OpenSubdiv limit stencils at ptex (face, u, v): (N, 6) position and unit normal."""
    text = _mesh_text(mesh) + f"{len(locations)}\n" + "".join(f"{int(f)} {u:.17g} {v:.17g}\n"
                                                              for f, u, v in locations)
    out = subprocess.run([str(exe), str(level), "1", "ptex"], input=text, capture_output=True, text=True,
                         check=True).stdout
    return np.array(out.replace("p ", " ").split(), dtype=np.float64).reshape(-1, 6)


# -- OpenSubdiv oracle ---------------------------------------------------------------------------------------------

def _valences(mesh: Mesh) -> set[int]:
    _, counts, indices = mesh
    edges, o = set(), 0
    for c in counts:
        f = indices[o:o + c]
        edges |= {tuple(sorted((f[k], f[(k + 1) % c]))) for k in range(c)}
        o += c
    return set(np.bincount(np.array(sorted(edges)).reshape(-1)).tolist())


def test_meshes_cover_the_extraordinary_cases():
    assert _valences(triangle_fan()) == {3, 5, 6} and 3 in triangle_fan()[1] and 4 in triangle_fan()[1]
    assert _valences(quad_icosahedron()) == {3, 4, 5} and set(quad_icosahedron()[1]) == {4}
    assert _valences(open_grid()) == {2, 3, 4} and _valences(cube()) == {3} and _valences(torus()) == {4}
    assert set(pentagonal_prism()[1]) == {4, 5}


@pytest.mark.parametrize("name", list(MESHES))
def test_matches_opensubdiv_index_by_index(osd, name):
    """Far's vertex and face order, refined points, limit positions, normals and tangents, levels 1..5."""
    mesh = MESHES[name]()
    points = mesh[0]
    size = _size(points)
    sub = _subdivision(mesh)
    for level in LEVELS:
        ref, faces = _run_limit(osd, mesh, level)
        refined, our_faces = sub.refine(points, level)
        positions, normals, limit_faces = sub.limit(points, level)
        t1, t2 = (m @ points for m in sub.tangent_matrices(level))

        assert our_faces.shape == faces.shape and np.array_equal(our_faces, faces), (name, level)
        assert np.array_equal(limit_faces, faces)
        assert len(positions) == len(ref) == sub.vertex_count(level)
        assert np.abs(refined - ref[:, 0:3]).max() <= 1e-9 * size, (name, level)
        assert np.abs(positions - ref[:, 3:6]).max() <= 1e-9 * size, (name, level)
        assert np.abs(sub.limit_matrix(level) @ points - positions).max() <= 1e-12 * size  # blocked == sparse
        assert _angles(normals, ref[:, 6:9]).max() <= 1e-6, (name, level)
        tangent_scale = np.abs(ref[:, 9:15]).max()
        assert np.abs(t1 - ref[:, 9:12]).max() <= 1e-9 * tangent_scale, (name, level)
        assert np.abs(t2 - ref[:, 12:15]).max() <= 1e-9 * tangent_scale, (name, level)


def test_cube_checked_values(osd):
    """Known values for the [-1, 1]^3 cube: corner limit 0.5 at level 0, face-centre limit 30.222/36 at L1."""
    mesh = cube()
    sub = _subdivision(mesh)
    positions0, normals0, _ = sub.limit(mesh[0], 0)
    assert np.abs(np.abs(positions0) - 0.5).max() <= 1e-15
    assert np.abs(normals0 - mesh[0] / np.sqrt(3)).max() <= 1e-15  # outward for an outward-wound cage
    positions1, _, _ = sub.limit(mesh[0], 1)
    centres = positions1[8:14]  # vertex children first, then one face point per face
    assert np.abs(np.abs(centres).max(axis=1) - 68 / 81).max() <= 1e-15  # 30.222/36 = 0.83951 = 68/81
    ref, _ = _run_limit(osd, mesh, 0)
    assert np.abs(positions0 - ref[:, 3:6]).max() <= 1e-15


def _irregular(faces: np.ndarray, n_verts: int) -> np.ndarray:
    """(N,) bool: extraordinary vertices (interior valence != 4, boundary with more than two faces)."""
    n_faces = np.bincount(faces.reshape(-1), minlength=n_verts)
    edges = np.sort(np.concatenate([faces[:, [k, (k + 1) % 4]] for k in range(4)]), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    boundary = np.zeros(n_verts, dtype=bool)
    boundary[unique[count == 1].reshape(-1)] = True
    return np.where(boundary, n_faces > 2, n_faces != 4)


@pytest.mark.parametrize("name", [*QUAD_MESHES, "box"])
def test_face_grids_are_opensubdiv_ptex_parameters(osd, name):
    """The limit at grid[f, i, j] equals OpenSubdiv's limit stencil at ptex face f, (u, v) = (i, j) / 2^L.

    Normals are compared away from extraordinary vertices: there OpenSubdiv's patches are Gregory end caps,
    whose corner tangents only approximate the limit, while the index-by-index test checks the exact limit
    normals.
    """
    mesh = box_surface(3, 4, 3) if name == "box" else MESHES[name]()
    sub = _subdivision(mesh)
    for level in (1, 3):
        locations, vertex = _grid_locations(sub, level)
        ref = _run_ptex(osd, mesh, level, locations)
        positions, normals, faces = sub.limit(mesh[0], level)
        assert np.abs(positions[vertex] - ref[:, :3]).max() <= 1e-9 * _size(mesh[0]), (name, level)
        regular = ~_irregular(faces, len(positions))[vertex]
        assert regular.mean() >= 0.5
        assert _angles(normals[vertex][regular], ref[regular, 3:]).max() <= 1e-6, (name, level)


# -- analytic and structural properties ----------------------------------------------------------------------------

def _bspline(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Uniform cubic B-spline basis (4, T) and its derivative at parameters t in [0, 1]."""
    b = np.stack([(1 - t) ** 3, 3 * t ** 3 - 6 * t ** 2 + 4, -3 * t ** 3 + 3 * t ** 2 + 3 * t + 1, t ** 3]) / 6
    d = np.stack([-3 * (1 - t) ** 2, 9 * t ** 2 - 12 * t, -9 * t ** 2 + 6 * t + 3, 3 * t ** 2]) / 6
    return b, d


def test_regular_patch_is_the_bicubic_bspline():
    """On a regular 7 x 7 sheet, the limit over an interior face is the bicubic uniform B-spline of its 16 points."""
    n = 7
    rng = np.random.default_rng(3)
    w = n + 1
    grid = np.array([[i, j, 0.0] for j in range(w) for i in range(w)]) + 0.25 * rng.standard_normal((w * w, 3))
    faces = [[j * w + i, j * w + i + 1, (j + 1) * w + i + 1, (j + 1) * w + i] for j in range(n) for i in range(n)]
    sub = Subdivision([4] * len(faces), [k for f in faces for k in f], len(grid))
    for fi, fj in ((3, 3), (2, 4), (1, 1)):  # faces whose corners are all interior valence-4 vertices
        f = fj * n + fi
        control = grid.reshape(w, w, 3)[fj - 1:fj + 3, fi - 1:fi + 3].transpose(1, 0, 2)  # [u index, v index]
        for level in (1, 2, 4):
            s = 2 ** level
            b, d = _bspline(np.arange(s + 1) / s)
            surface = np.einsum("ai,bj,abk->ijk", b, b, control)
            du = np.einsum("ai,bj,abk->ijk", d, b, control)
            dv = np.einsum("ai,bj,abk->ijk", b, d, control)
            cells = sub.face_grids(level)[f]
            positions, normals, _ = sub.limit(grid, level)
            assert np.abs(positions[cells] - surface).max() <= 1e-12, (f, level)
            normal = np.cross(du, dv).reshape(-1, 3)
            assert _angles(normals[cells].reshape(-1, 3), normal).max() <= 1e-9, (f, level)


@pytest.mark.parametrize("name", ["cube", "open_grid", "quad_icosahedron", "torus"])
def test_limit_of_refined_cage_is_the_same_surface(name):
    """Cage refined once, at level L - 1, gives the limit of the cage at level L at the same surface points."""
    points, counts, indices = MESHES[name]()
    sub = Subdivision(counts, indices, len(points))
    refined, faces1 = sub.refine(points, 1)
    sub1 = Subdivision([4] * len(faces1), faces1.reshape(-1), len(refined))
    for level in (2, 3):
        pos, nrm, _ = sub.limit(points, level)
        pos1, nrm1, _ = sub1.limit(refined, level - 1)
        g = sub.face_grids(level)  # control face f's quadrant j is its level-1 child 4 f + j
        g1 = sub1.face_grids(level - 1).reshape(len(counts), 4, *sub1.face_grids(level - 1).shape[1:])
        h = g1.shape[-1] - 1
        quadrants = [(slice(0, h + 1), slice(0, h + 1)), (slice(h, None), slice(0, h + 1)),
                     (slice(h, None), slice(h, None)), (slice(0, h + 1), slice(h, None))]
        for j, (su, sv) in enumerate(quadrants):
            a, b = g[:, su, sv], g1[:, j]
            assert np.abs(pos[a] - pos1[b]).max() <= 1e-12 * _size(points)
            assert _angles(nrm[a].reshape(-1, 3), nrm1[b].reshape(-1, 3)).max() <= 1e-9


def test_limit_of_refined_ngon_cage_is_the_same_surface():
    """Same property with triangles and boundaries (matched by position, bijectively)."""
    points, counts, indices = triangle_fan()
    sub = Subdivision(counts, indices, len(points))
    refined, faces1 = sub.refine(points, 1)
    sub1 = Subdivision([4] * len(faces1), faces1.reshape(-1), len(refined))
    pos, nrm, _ = sub.limit(points, 3)
    pos1, nrm1, _ = sub1.limit(refined, 2)
    dist, match = cKDTree(pos1).query(pos)
    assert dist.max() <= 1e-12 and len(np.unique(match)) == len(pos)
    assert _angles(nrm, nrm1[match]).max() <= 1e-9


@pytest.mark.parametrize("name", list(MESHES))
def test_vertex_children_keep_their_limit_and_normals_are_unit(name):
    """The first N_(L-1) vertices of level L are the level-(L-1) vertices' children: same limit points."""
    points, counts, indices = MESHES[name]()
    sub = Subdivision(counts, indices, len(points))
    previous = None
    for level in (1, 2, 3, 4):
        positions, normals, _ = sub.limit(points, level)
        assert np.abs(np.linalg.norm(normals, axis=1) - 1).max() <= 1e-12
        if previous is not None:
            n = len(previous[0])
            assert np.abs(positions[:n] - previous[0]).max() <= 1e-12 * _size(points)
            assert _angles(normals[:n], previous[1]).max() <= 1e-9
        previous = positions, normals


def test_sphere_cage_limit_is_smooth():
    """A 3 x 3 x 3 box projected on the unit sphere: neighbouring limit normals differ little, halving per level."""
    points, counts, indices = box_surface(3, 3, 3)
    points = points / np.linalg.norm(points, axis=1)[:, None]
    sub = Subdivision(counts, indices, len(points))
    worst = []
    for level in (2, 3, 4):
        positions, normals, faces = sub.limit(points, level)
        edges = np.concatenate([faces[:, [k, (k + 1) % 4]] for k in range(4)])
        worst.append(np.degrees(_angles(normals[edges[:, 0]], normals[edges[:, 1]]).max()))
        radial = positions / np.linalg.norm(positions, axis=1)[:, None]
        assert np.einsum("ij,ij->i", radial, normals).min() >= 0.93  # outward and close to radial
    assert worst[-1] <= 2.5
    assert worst[1] <= 0.55 * worst[0] and worst[2] <= 0.55 * worst[1]


@pytest.mark.parametrize("name", ["pentagonal_prism", "open_grid", "quad_icosahedron"])
def test_operator_rows_are_affine(name):
    """Refinement and limit rows sum to 1 (translation invariance), tangent rows to 0; shapes (N_L, n_points)."""
    points, counts, indices = MESHES[name]()
    sub = Subdivision(counts, indices, len(points))
    for level in (1, 3):
        n = sub.vertex_count(level)
        for m in (sub.refinement_matrix(level), sub.limit_matrix(level)):
            assert isinstance(m, sp.csr_matrix) and m.shape == (n, len(points))
            assert np.abs(np.asarray(m.sum(axis=1)).ravel() - 1).max() <= 1e-13
        for m in sub.tangent_matrices(level):
            assert isinstance(m, sp.csr_matrix) and m.shape == (n, len(points))
            assert np.abs(np.asarray(m.sum(axis=1)).ravel()).max() <= 1e-12
    assert sub.limit_matrix(3) is sub.limit_matrix(3)  # cached


def _edge_border(grid: np.ndarray, k: int) -> np.ndarray:
    """Grid vertices along a control face's edge k, from its corner k to corner k + 1."""
    return [grid[:, 0], grid[-1, :], grid[::-1, -1], grid[0, ::-1]][k]


@pytest.mark.parametrize("name", QUAD_MESHES)
def test_face_grids_share_borders_and_cover_the_surface(name):
    points, counts, indices = MESHES[name]()
    sub = Subdivision(counts, indices, len(points))
    quads = np.asarray(indices).reshape(-1, 4)
    for level in (0, 1, 3):
        grids = sub.face_grids(level)
        s = 2 ** level + 1
        assert grids.shape == (len(quads), s, s) and grids.dtype == np.int64
        assert np.array_equal(grids[:, [0, -1, -1, 0], [0, 0, -1, -1]], quads)  # vertex children keep their ids
        assert all(len(np.unique(g)) == s * s for g in grids)
        assert np.array_equal(np.unique(grids), np.arange(sub.vertex_count(level)))
        # Every cage edge's two faces list the same vertices along it, in opposite directions.
        seen: dict[tuple[int, int], np.ndarray] = {}
        shared = 0
        for f, q in enumerate(quads):
            for k in range(4):
                a, b = int(q[k]), int(q[(k + 1) % 4])
                border = _edge_border(grids[f], k)
                if (b, a) in seen:
                    assert np.array_equal(seen[(b, a)], border[::-1])
                    shared += 1
                seen[(a, b)] = border
        assert shared > 0
        # Each level-L quad lies in one grid cell: the grids are exactly the level-L faces.
        cells = np.stack([grids[:, :-1, :-1], grids[:, 1:, :-1], grids[:, 1:, 1:], grids[:, :-1, 1:]], -1)
        assert np.array_equal(np.sort(cells.reshape(-1, 4), axis=0), np.sort(sub.faces(level), axis=0))
    assert np.array_equal(sub.face_grids(3), _subdivision(MESHES[name]()).face_grids(3))  # deterministic


def test_degenerate_surface_gives_nan_normals():
    _, counts, indices = cube()
    positions, normals, _ = Subdivision(counts, indices, 8).limit(np.zeros((8, 3)), 2)
    assert np.all(positions == 0) and np.isnan(normals).all()


def test_outputs_are_read_only_and_points_validated():
    points, counts, indices = cube()
    sub = Subdivision(counts, indices, len(points))
    positions, normals, faces = sub.limit(points, 2)
    assert positions.flags.writeable and normals.flags.writeable and not faces.flags.writeable
    assert not sub.face_grids(2).flags.writeable
    with pytest.raises(ValueError, match=r"points: expected shape \(8, 3\)"):
        sub.limit(points[:7], 1)
    with pytest.raises(ValueError, match="level"):
        sub.refine(points, -1)
    with pytest.raises(ValueError, match="level"):
        sub.refine(points, 1.5)


def test_ngon_cages_refuse_grids_and_level_zero():
    points, counts, indices = pentagonal_prism()
    sub = Subdivision(counts, indices, len(points))
    with pytest.raises(ValueError, match="face 0: face_grids needs quad control faces"):
        sub.face_grids(2)
    with pytest.raises(ValueError, match="level: 0 needs an all-quad cage"):
        sub.limit(points, 0)
    positions, _, faces = sub.limit(points, 1)
    assert faces.shape == (30, 4) and len(positions) == 10 + 7 + 15


@pytest.mark.parametrize("counts, indices, n_points, message", [
    ([4, 4], [0, 1, 2, 3, 0, 3, 4, 9], 5, r"face 1: vertex index 9 is outside \[0, 5\)"),
    ([4, 2], [0, 1, 2, 3, 0, 1], 4, "face 1: face_vertex_counts is 2"),
    ([4], [0, 1, 2], 4, "expected sum"),
    ([4], [0, 1, 1, 2], 3, "face 0: a vertex appears twice"),
    ([3, 3, 3], [0, 1, 2, 1, 0, 3, 0, 1, 4], 5, r"face 2: edge \(0, 1\) already has two faces"),
    ([3, 3], [0, 1, 2, 0, 1, 3], 4, r"face 1: edge \(0, 1\) runs the same way in face 0"),
    ([3, 3], [0, 1, 2, 0, 3, 4], 6, "point 5 is used by no face"),
    ([3, 3], [0, 1, 2, 0, 3, 4], 5, "vertex 0 is non-manifold"),  # two fans meeting at a vertex (bow tie)
])
def test_bad_topology_is_named(counts, indices, n_points, message):
    with pytest.raises(ValueError, match=message):
        Subdivision(counts, indices, n_points)
