"""Pictures people look at: scans, true surfaces and markers, rendered on the CPU to PNG.

``posable render`` and the demo call :func:`render_request`; the shading itself is
:mod:`pipeline.pictures.render` (Embree ray casting, no GPU).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.formats.arrays import read_npz
from pipeline.formats.images import contact_sheet, write_png
from pipeline.formats.meshes import read_scan_mesh
from pipeline.pictures.render import VIEWS, depth_image, frame_bounds, overlay_points, render_mesh

SKIN_GREY = (200, 190, 182)


def _camera(points: np.ndarray, view: str, width: int):
    if view not in VIEWS:
        raise InputError("--view", f"unknown view '{view}' (known: {', '.join(VIEWS)})")
    lo, hi = points.min(axis=0), points.max(axis=0)
    return frame_bounds(lo, hi, view, width=width, height=round(width * 0.75))


def scan_picture(ply: Path, view: str = "front", width: int = 800) -> np.ndarray:
    """A range scan with its recorded colours (holes show the background), ``(H, W, 3) uint8``."""
    mesh = read_scan_mesh(ply)
    if mesh.colours is None:
        raise InputError(ply, "the scan has no vertex colours to show")
    camera = _camera(mesh.points, view, width)
    return render_mesh(mesh.points, mesh.faces, camera, colours=mesh.colours, colours_on="vertices")


def truth_picture(session: Path, name: str, view: str = "front", width: int = 800,
                  markers: bool = True) -> np.ndarray:
    """The true surface of a scan or held-out pose of a virtual session, with its marker dots."""
    truth_dir = session / "truth"
    index_path = truth_dir / "truth.json"
    if not index_path.is_file():
        raise InputError(session, "not a virtual session (no truth/truth.json)")
    index = json.loads(index_path.read_text())
    kind = "scans" if name in index["scans"] else "heldout" if name in index["heldout"] else None
    if kind is None:
        raise InputError(index_path, f"no scan or held-out pose named '{name}'")
    truth = read_npz(truth_dir / kind / f"{name}.npz")
    triangles = read_npz(truth_dir / "subject.npz")["triangles"]
    surface = truth["surface"].astype(np.float64)
    camera = _camera(surface, view, width)
    image = render_mesh(surface, triangles, camera, colours=np.array([SKIN_GREY] * len(surface), np.uint8),
                        colours_on="vertices")
    if markers:
        from pipeline.session import load_markerset

        markerset = load_markerset(session / "markerset.toml")
        colours = np.array([markerset.colours[m.colour] for m in markerset.markers], dtype=np.uint8)
        shown = truth["marker_painted"] if "marker_painted" in truth else np.ones(len(colours), bool)
        depth = depth_image(surface, triangles, camera)
        image = overlay_points(image, camera, truth["markers"][shown], colours[shown],
                               radius_px=max(2.0, width / 250), depth=depth)
    return image


def render_request(source: Path, out: Path, scan: str | None = None, truth: str | None = None,
                   view: str = "front", width: int = 800, markers: bool = True) -> Path:
    """What ``posable render`` does: a PLY file, a session's scan or a true surface -> ``out`` PNG."""
    if out.suffix.lower() != ".png":
        raise InputError(out, "the output must be a .png file")
    if source.is_file() and source.suffix.lower() in (".ply", ".obj"):
        image = scan_picture(source, view, width)
    elif source.is_dir() and scan:
        from pipeline.session import load_session

        image = scan_picture(load_session(source).scan(scan).file, view, width)
    elif source.is_dir() and truth:
        image = truth_picture(source, truth, view, width, markers)
    else:
        raise InputError(source, "expected a .ply/.obj file, or a session folder with --scan NAME or --truth NAME")
    write_png(out, image)
    return out


def session_pictures(session: Path, folder: Path, width: int = 640) -> list[Path]:
    """The pictures of a virtual session that the docs and the demo show; returns their paths."""
    from pipeline.session import load_session

    s = load_session(session)
    written = []
    subject = np.concatenate([truth_picture(session, "reference", v, width) for v in ("front", "back")], axis=1)
    write_png(folder / "subject.png", subject)
    written.append(folder / "subject.png")
    write_png(folder / "reference_scan.png", scan_picture(s.scan(s.reference_scan).file, "three-quarter", width))
    written.append(folder / "reference_scan.png")
    sheet_scans = [x for x in s.scans if x.dataset != "reference"][:: max(1, len(s.scans) // 8)][:8]
    if sheet_scans:
        tiles = [scan_picture(x.file, "front", width // 2) for x in sheet_scans]
        sheet = contact_sheet(tiles, columns=min(4, len(tiles)), labels=[x.name for x in sheet_scans])
        write_png(folder / "scans.png", sheet)
        written.append(folder / "scans.png")
    return written
