"""``posable report``: one static HTML page about an asset, its stages, its figures and its pictures.

:func:`write_report` writes ``OUT/index.html`` and ``OUT/pictures/*.png``. The page needs nothing but a browser
opening the file: the style is inline, the pictures are relative files beside it, there is no script, no web font
and no network resource. Sections (``docs/report.md`` explains how to read them):

* *What this is*: the subject, the session, the preset, the scans by data set, the posable versions, and each
  stage's layer with a link to it (``asset.usda`` first);
* *Markers*: dots found and labelled per scan (the markers layers), recall and label accuracy against the truth;
* *Solve*: the solve report of ``rig/skeleton.usda`` (residual per scan and per data set, outliers), bone lengths
  and held-out IK against the truth;
* *Template*: the cage's figures (:func:`pipeline.stages.template.summary_rows`);
* *Displacement*: coverage per scan (``examples.usda``), the displaced surface against the truth;
* *Interpolation*: each method's error at the held-out poses (mean, 95th percentile, max), leave-one-out, per
  region;
* *Pictures*: the paper's figures regenerated from this asset, with captions.

The figures against the truth are :func:`pipeline.metrics.evaluate`'s (given as ``metrics``, or computed here
when a truth folder is known). A stage that has not run reads "not run"; the page is written all the same.
Every string on the page goes through :func:`html.escape`.
"""

from __future__ import annotations

import html
import logging
import os
import shutil
import struct
import tempfile
import urllib.parse
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.asset import (
    AssetLayout,
    checked_output_folder,
    claim_folder,
    is_claimed_by,
    open_asset,
    read_asset_record,
    read_layer_stamp,
    recorded_seconds,
    write_text_atomically,
)
from pipeline.errors import InputError

log = logging.getLogger("posable.report")

PICTURES_FOLDER = "pictures"
"""The pictures' folder inside the report folder."""


# --------------------------------------------------------------------------------------------
# the pictures and their captions


@dataclass(frozen=True)
class Figure:
    """A picture the report knows: its file name (``{scan}``/``{take}`` filled in), title and caption."""

    key: str
    pattern: str
    title: str
    caption: str
    needs: str
    """What must have run for it (shown when the picture is absent)."""


FIGURES: tuple[Figure, ...] = (
    Figure("subject", "subject.png", "The virtual subject",
           "The true surface of the virtual subject at the reference pose with its painted marker positions, "
           "front and back: what the scans are taken of (virtual sessions only).", "a virtual session's truth"),
    Figure("reference_scan", "reference_scan.png", "Fig. 2c: marker dots on the reference scan",
           "The reference scan in its recorded colours from three-quarter view, with the marker dots the markers "
           "stage looks for; the holes are where no scanner head could see.", "the session's scans"),
    Figure("scans", "scans.png", "The scans",
           "A sample of the session's scans, front view, in their recorded colours.", "the session's scans"),
    Figure("cage", "cage.png", "Fig. 3: the skeleton-driven control cage",
           "Left: the reference scan with the control cage posed by its solved skeleton (edges dotted, control "
           "points as discs). Right: the Catmull-Clark limit surface of the cage, its faces tinted by data set "
           "(torso blue, shoulder gold, arm green).", "the template stage"),
    Figure("displacement", "displacement_{scan}.png", "Fig. 5: displacement before and after hole filling",
           "One example's displacement on its posed template: measured only (holes grey), after the thin-plate hole "
           "filling of eq. 4, and the displaced surface. Blue is no displacement, cyan outward, magenta inward.",
           "the displace stage"),
    Figure("blend_weights", "body_blend_weights.png", "Fig. 6: blending weights",
           "The body in an arm, a shoulder and a torso example pose, each coloured by that data set's blending "
           "weight (white 0, full colour 1), and all three together with the right side mirrored from the left.",
           "the displace stage"),
    Figure("interpolation", "body_interpolation.png", "Fig. 7: interpolation against static displacement",
           "Grey: the k-NN body at poses from the reference pose to an arm example (top) and to a shoulder example "
           "(bottom). Red, at the right: the static body at the last pose (the reference scan's displacement on "
           "the posed template), which misses what the examples add.", "the displace stage"),
    Figure("error", "body_error.png", "Error heat map at a held-out pose",
           "A held-out pose solved from its markers; the static and the k-NN body coloured by the distance of "
           "each point to the true surface, 0 (dark blue) to 10 mm (red).", "the displace stage and the truth"),
    Figure("edits", "body_edits.png", "Fig. 8: edits",
           "The body as scanned, with forearms 6 cm shorter, 20 % thinner and 44 % fatter, in one pose.",
           "the displace stage"),
    Figure("take", "take_{take}.png", "Contact sheet of the take",
           "Frames of the baked take {take}, read back through its shot layer (anim/{take}/shot.usda) as a DCC "
           "would, from one camera.", "a bake"),
)


@dataclass
class Picture:
    """A picture on the page: ``file`` relative to the report folder, or ``None`` with ``reason``."""

    figure: Figure
    name: str
    file: str | None = None
    reason: str = ""
    size: tuple[int, int] | None = None
    failed: bool = False
    fields: dict[str, str] = field(default_factory=dict)


def png_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's header, or None if it is not a PNG."""
    with open(path, "rb") as handle:
        head = handle.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", head[16:24])


def _takes(layout: AssetLayout) -> list[str]:
    anim = layout.root / "anim"
    return sorted(p.name for p in anim.iterdir() if (p / "shot.usda").is_file()) if anim.is_dir() else []


def _render_pictures(layout: AssetLayout, session: Any, truth_dir: Path | None, folder: Path) -> dict[str, str]:
    """Draw every picture the asset allows into ``folder``; returns ``{file name: reason}`` for those that failed
    (the others are simply there)."""
    from pipeline.formats.images import contact_sheet, write_png

    failed: dict[str, str] = {}
    folder.mkdir(parents=True, exist_ok=True)

    def attempt(name: str, draw: Callable[[], object]) -> None:
        try:
            draw()
        except Exception as exc:  # a picture that cannot be drawn is reported on the page, not fatal
            log.warning("report: %s could not be drawn: %s", name, exc, exc_info=True)
            failed[name] = f"could not be drawn: {type(exc).__name__}: {exc}"

    if session is not None:
        from pipeline.pictures.scans import scan_picture, session_pictures

        if (session.truth_dir / "truth.json").is_file():
            attempt("subject.png", lambda: session_pictures(session.root, folder))
        else:
            def real_session() -> None:
                write_png(folder / "reference_scan.png",
                          scan_picture(session.scan(session.reference_scan).file, "three-quarter", 640))
                scans = [s for s in session.scans if s.dataset != "reference"][:: max(1, len(session.scans) // 8)]
                if scans[:8]:
                    tiles = [scan_picture(s.file, "front", 320) for s in scans[:8]]
                    write_png(folder / "scans.png", contact_sheet(tiles, min(4, len(tiles)), [s.name for s in
                                                                                            scans[:8]]))
            attempt("reference_scan.png", real_session)
    if layout.cage_layer.is_file() and layout.skeleton_layer.is_file() and session is not None:
        from pipeline.pictures.cage import cage_picture

        attempt("cage.png", lambda: write_png(folder / "cage.png",
                                              cage_picture(layout.root, session.reference_scan, "front", 900)))
    if layout.examples_layer.is_file():
        try:
            from pipeline.pictures.displacement import displacement_pictures
        except ImportError:
            displacement_pictures = None
        if displacement_pictures is not None:
            attempt("displacement_{scan}.png", lambda: displacement_pictures(layout.root, folder))
        from pipeline.pictures.body import body_pictures

        truth = truth_dir if truth_dir is not None and (truth_dir / "truth.json").is_file() else None
        attempt("body_blend_weights.png", lambda: body_pictures(layout.root, folder, truth))
    for take in _takes(layout):
        from pipeline.pictures.take import take_contact_sheet

        attempt(f"take_{take}.png", lambda take=take: write_png(folder / f"take_{take}.png",
                                                                take_contact_sheet(layout.root, take)))
    return failed


def _collect_pictures(source: Path, target: Path, layout: AssetLayout, failed: dict[str, str], rendered: bool
                      ) -> list[Picture]:
    """The page's pictures: each figure found in ``source``, copied into ``target`` (unless they are one folder),
    then every other PNG of ``source``; figures without a file say why."""
    target.mkdir(parents=True, exist_ok=True)
    pngs = sorted(p.name for p in source.glob("*.png")) if source.is_dir() else []
    used: set[str] = set()
    out: list[Picture] = []
    takes = _takes(layout)
    for figure in FIGURES:
        if "{scan}" in figure.pattern:
            names = [n for n in pngs if n.startswith("displacement_") and
                     not n.endswith(("_measured.png", "_filled.png", "_surface.png"))]
            used.update(n for n in pngs if n.startswith("displacement_"))
            found = [(n, {"scan": n[len("displacement_"):-len(".png")]}) for n in names]
        elif "{take}" in figure.pattern:
            found = [(n, {"take": n[len("take_"):-len(".png")]}) for n in pngs if n.startswith("take_")]
            missing = [t for t in takes if f"take_{t}.png" not in pngs]
            found += [(f"take_{t}.png", {"take": t}) for t in missing]
        else:
            found = [(figure.pattern, {})]
        if not found:
            found = [(figure.pattern, {"scan": "", "take": ""})]
        for name, fields in found:
            used.add(name)
            picture = Picture(figure, name, fields=fields)
            src = source / name
            if src.is_file() and png_size(src) is not None:
                dst = target / name
                if src.resolve() != dst.resolve():
                    _copy_atomically(src, dst)
                picture.file = f"{PICTURES_FOLDER}/{name}"
                picture.size = png_size(dst)
            elif figure.key == "take" and not takes:
                continue  # no take baked: nothing to say
            else:
                key = next((k for k in failed if _matches(k, name)), None)
                picture.reason = failed[key] if key else (f"needs {figure.needs}" if rendered else
                                                          f"not among the pictures of {source} (needs {figure.needs})")
                picture.failed = key is not None
            out.append(picture)
    for name in pngs:
        if name not in used:
            dst = target / name
            if (source / name).resolve() != dst.resolve():
                _copy_atomically(source / name, dst)
            other = Figure("other", name, name, "", "")
            out.append(Picture(other, name, f"{PICTURES_FOLDER}/{name}", size=png_size(dst)))
    return out


def _matches(key: str, name: str) -> bool:
    """Whether a failed drawing ``key`` (a file name, maybe with ``{scan}``) accounts for picture ``name``."""
    if key == name:
        return True
    grouped = {"subject.png": ("subject.png", "reference_scan.png", "scans.png"),
               "reference_scan.png": ("reference_scan.png", "scans.png"),
               "body_blend_weights.png": ("body_blend_weights.png", "body_interpolation.png", "body_error.png",
                                          "body_edits.png")}
    if name in grouped.get(key, ()):
        return True
    return "{scan}" in key and name.startswith("displacement_")


def _copy_atomically(src: Path, dst: Path) -> None:
    from pipeline.asset import atomic_path

    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


# --------------------------------------------------------------------------------------------
# HTML pieces


def esc(value: object) -> str:
    """Any value as escaped HTML text."""
    return html.escape(str(value), quote=True)


def _num(value: object, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    try:
        return f"{float(value):.{digits}f}"  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return str(value)


def table(headers: Sequence[str], rows: Iterable[Sequence[object]], caption: str = "",
          numeric: Sequence[bool] | None = None) -> str:
    """An HTML table; cell values are escaped (strings that are already HTML: wrap them in :class:`Raw`)."""
    numeric = numeric or [i > 0 for i in range(len(headers))]
    head = "".join(f'<th{" class=num" if n else ""}>{esc(h)}</th>' for h, n in zip(headers, numeric, strict=True))
    body = []
    for row in rows:
        cells = "".join(f'<td{" class=num" if n else ""}>{c if isinstance(c, Raw) else esc(c)}</td>'
                        for c, n in zip(row, numeric, strict=True))
        body.append(f"<tr>{cells}</tr>")
    cap = f"<caption>{esc(caption)}</caption>" if caption else ""
    thead = f"<thead><tr>{head}</tr></thead>" if any(headers) else ""
    return f"<table>{cap}{thead}<tbody>{''.join(body)}</tbody></table>\n"


class Raw(str):
    """A string that is already HTML (built from escaped pieces)."""


def not_run(what: str) -> str:
    return f'<p class="notrun">not run: {esc(what)}</p>\n'


def note(text: str) -> str:
    return f'<p class="note">{esc(text)}</p>\n'


def link(target: Path, out_dir: Path, text: str | None = None) -> Raw:
    """A relative link from the report folder to ``target``."""
    rel = Path(os.path.relpath(target, out_dir)).as_posix()
    return Raw(f'<a href="{esc(urllib.parse.quote(rel))}">{esc(text or target.name)}</a>')


STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; margin: 0;
       color: #1d232a; background: #f6f7f9; line-height: 1.45; }
header { background: #24303c; color: #fff; padding: 1.2em 2em; }
header h1 { margin: 0 0 .2em; font-size: 1.6em; }
header p { margin: .2em 0; color: #d6dde4; }
header a { color: #9fd0ff; }
nav { background: #e8ecf0; padding: .5em 2em; position: sticky; top: 0; border-bottom: 1px solid #cfd6dd; }
nav a { margin-right: 1.2em; color: #24303c; text-decoration: none; font-weight: 600; }
main { padding: 0 2em 3em; max-width: 1400px; }
section { background: #fff; border: 1px solid #dde2e7; border-radius: 6px; margin: 1.5em 0; padding: .5em 1.5em 1em; }
h2 { border-bottom: 2px solid #24303c; padding-bottom: .2em; }
h3 { margin-bottom: .3em; }
table { border-collapse: collapse; margin: .6em 0 1em; font-size: .92em; }
caption { text-align: left; font-weight: 600; padding: .3em 0; }
th, td { border: 1px solid #d0d6dc; padding: .25em .7em; vertical-align: top; max-width: 42em; }
th { background: #eef1f4; text-align: left; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
tbody tr:nth-child(even) { background: #f8f9fb; }
.notrun { color: #8a5a00; background: #fff6e0; border-left: 4px solid #e0a800; padding: .4em .8em; }
.error { color: #8a1010; background: #fde8e8; border-left: 4px solid #d03030; padding: .4em .8em; }
.note { color: #4a5560; font-size: .92em; }
figure { margin: 1.2em 0 2em; }
figure img { max-width: 100%; height: auto; border: 1px solid #d0d6dc; background: #fff; }
figcaption { max-width: 60em; color: #333; }
figcaption b { display: block; font-size: 1.05em; margin-bottom: .2em; }
.tables { display: flex; flex-wrap: wrap; gap: 0 2.5em; align-items: flex-start; }
code { background: #eef1f4; padding: 0 .25em; border-radius: 3px; }
"""


# --------------------------------------------------------------------------------------------
# the sections


@dataclass
class _Context:
    layout: AssetLayout
    out_dir: Path
    session: Any
    session_dir: Path
    session_error: str
    truth_dir: Path | None
    metrics: dict[str, Any]
    pictures: list[Picture]


def _truth_rows(ctx: _Context, name: str) -> str:
    """The headline rows of evaluate section ``name`` as a table, or a line saying why there are none."""
    from importlib import import_module

    if name not in ctx.metrics:
        if ctx.metrics:
            return note(f"the evaluation has no '{name}' figures (measured before that stage ran, or by a posable "
                        "that does not measure it)")
        return note("not measured against a truth: a virtual session's report has these figures "
                    "(posable report ASSET --truth SESSION/truth)")
    module = import_module(f"pipeline.metrics.{name}")
    return table(("against the truth", "value"), module.rows(ctx.metrics[name]))


def _summary(ctx: _Context) -> str:
    layout, session = ctx.layout, ctx.session
    record = read_asset_record(layout)
    parts = []
    if session is None:
        parts.append(f'<p class="error">the session could not be read: {esc(ctx.session_error)}</p>')
        rows: list[Sequence[object]] = [("session folder", str(ctx.session_dir))]
    else:
        synth = dict(session.synth or {})
        preset = (f"{synth.get('preset', '?')} (virtual session, seed {synth.get('seed', '?')})" if synth
                  else "none: real scans")
        rows = [("subject", session.subject), ("session", session.name),
                ("session folder", link(session.root / "session.toml", ctx.out_dir, str(session.root))),
                ("preset", preset), ("scans", len(session.scans)), ("reference scan", session.reference_scan),
                ("markers in the marker set", len(session.markerset.markers)),
                ("scanner units", session.units), ("named poses", len(session.poses))]
    rows += [("asset folder", link(layout.root / "posable.json", ctx.out_dir, str(layout.root))),
             ("asset built by", f"posable {record.get('posable', '?')}"),
             ("report written by", f"posable {__version__}"),
             ("truth", str(ctx.truth_dir) if ctx.truth_dir else "none (figures against the truth are left out)")]
    parts.append(table(("", ""), rows, numeric=(False, False)))
    if session is not None:
        by_set: dict[str, list[str]] = {}
        for scan in session.scans:
            by_set.setdefault(scan.dataset, []).append(scan.name)
        parts.append(table(("data set", "scans", "names"), [(d, len(n), ", ".join(n)) for d, n in by_set.items()],
                           "scans by data set", numeric=(False, True, False)))
    parts.append(_stages_table(ctx))
    return "".join(parts)


def _stages_table(ctx: _Context) -> str:
    layout = ctx.layout
    session = ctx.session
    scans = [s.name for s in session.scans] if session is not None else []

    def many(paths: list[Path]) -> tuple[object, str]:
        have = [p for p in paths if p.is_file()]
        if not paths:
            return "-", "unknown"
        status = "ran" if len(have) == len(paths) else "not run" if not have else f"{len(have)} of {len(paths)}"
        first = have[0] if have else paths[0]
        return (link(first.parent, ctx.out_dir, f"{first.parent.name}/ ({len(have)} files)") if have else
                f"{first.parent.name}/"), status

    rows: list[Sequence[object]] = []
    for stage, what, paths in (
        ("ingest", "scans as USD", [layout.scan_layer(s) for s in scans]),
        ("markers", "marker dots per scan", [layout.markers_layer(s) for s in scans]),
    ):
        where, status = many(paths)
        rows.append((stage, what, where, status, _stamp_version(paths)))
    for stage, what, path in (("solve", "skeleton, poses, local markers", layout.skeleton_layer),
                              ("template", "control cage", layout.cage_layer)):
        rows.append((stage, what, link(path, ctx.out_dir, path.relative_to(layout.root).as_posix())
                     if path.is_file() else path.relative_to(layout.root).as_posix(),
                     "ran" if path.is_file() else "not run", _stamp_version([path])))
    where, status = many([layout.displacement_texture(s) for s in scans])
    rows.append(("displace", "displacement atlases (EXR)", where, status, ""))
    path = layout.examples_layer
    rows.append(("displace", "examples", link(path, ctx.out_dir) if path.is_file() else path.name,
                 "ran" if path.is_file() else "not run", _stamp_version([path])))
    path = layout.asset_layer
    rows.append(("compose", "the delivered asset", link(path, ctx.out_dir) if path.is_file() else path.name,
                 "ran" if path.is_file() else "not run", _stamp_version([path])))
    for take in _takes(layout):
        shot = layout.anim_dir(take) / "shot.usda"
        rows.append(("bake", f"take {take}", link(shot, ctx.out_dir, f"anim/{take}/shot.usda"), "ran",
                     _stamp_version([shot])))
    return table(("stage", "what", "file", "status", "posable"), rows, "stages and their files",
                 numeric=(False,) * 5)


def _stamp_version(paths: Sequence[Path]) -> str:
    versions = set()
    for p in paths:
        if p.is_file() and p.suffix in (".usda", ".usdc", ".usd"):
            stamp = read_layer_stamp(p)
            if stamp and "version" in stamp:
                versions.add(str(stamp["version"]))
    return ", ".join(sorted(versions))


def _markers(ctx: _Context) -> str:
    from pipeline.usd.markers import read_markers

    session, layout = ctx.session, ctx.layout
    if session is None:
        return not_run("the session could not be read")
    if not any(layout.markers_layer(s.name).is_file() for s in session.scans):
        return not_run("the markers stage (posable markers ASSET)")
    truth = ctx.metrics.get("markers", {}).get("per_scan", {})
    rows = []
    for scan in session.scans:
        path = layout.markers_layer(scan.name)
        if not path.is_file():
            rows.append((scan.name, scan.dataset, "not run", "", "", "", "", "", ""))
            continue
        status = [r.status for r in read_markers(path)]
        painted = len(session.markerset.for_dataset(scan.dataset))
        t = truth.get(scan.name, {})
        rows.append((scan.name, scan.dataset, len(status), status.count("labelled"), status.count("doubtful"),
                     status.count("unlabelled"), painted - status.count("labelled"),
                     _num(t.get("recall"), 3) if t else "-", t.get("wrong_labels", "-") if t else "-"))
    headers = ("scan", "data set", "found", "labelled", "doubtful", "unlabelled", "painted, not labelled",
               "recall (truth)", "wrong labels (truth)")
    return ('<div class="tables">' + _truth_rows(ctx, "markers") + "</div>" +
            table(headers, rows, "dots per scan", numeric=(False, False, *([True] * 7))))


def _by_scan(entries) -> dict[str, list[str]]:
    """The solve report's ``"scan:..."`` entries (``scan:joint`` pairs, ``scan:label:distance`` outliers) as scan ->
    what follows the scan, in their order."""
    out: dict[str, list[str]] = {}
    for entry in entries:
        scan, _, rest = str(entry).partition(":")
        out.setdefault(scan, []).append(rest)
    return out


def _solve(ctx: _Context) -> str:
    from pipeline.usd.skeleton import read_skeleton

    layout = ctx.layout
    if not layout.skeleton_layer.is_file():
        return not_run("the solve stage (posable solve ASSET)")
    report = read_skeleton(layout.skeleton_layer).report
    datasets = {s.name: s.dataset for s in ctx.session.scans} if ctx.session is not None else {}
    head = table(("solve", ""), [
        ("minimiser", f"{report.method or '?'} (robust loss: {report.robust})"),
        ("marker model", report.markers),
        ("mirror pairs (asymmetry RMS, mm)", f"{report.mirror_pairs} ({_num(report.mirror_asymmetry_mm)})"),
        ("residual RMS (mm)", _num(report.rms_mm)),
        ("iterations", report.iterations), ("converged", _num(report.converged)),
        ("seconds", _num(recorded_seconds(layout, "solve", "seconds"), 1)),  # posable.json: not in the layer
        ("outliers", len(report.outliers)),
        ("joints underdetermined in a scan", len(report.underdetermined)),
        ("rotations held for the skeleton (tolerance, mm)", f"{len(report.held)} ({_num(report.hold_mm)})"),
        ("markers not used", ", ".join(report.unused_markers) or "none"),
    ], numeric=(False, False))
    parts = ['<div class="tables">', head, _truth_rows(ctx, "solve")]
    per_set = dict(report.residual_dataset_mm)
    if per_set:
        parts.append(table(("data set", "residual RMS (mm)"), [(k, _num(v)) for k, v in per_set.items()],
                           "residual per data set"))
    blend = report.blend_by_joint
    if blend:
        parts.append(table(("joint", "follows", "median", "largest"),
                           [(j, k, _num(v[0]), _num(v[1])) for j, shares in blend.items()
                            for k, v in shares.items()], "skin blend weights on the next joints",
                           numeric=(False, False, True, True)))
    bones = ctx.metrics.get("solve", {}).get("bones", {})
    if bones:
        parts.append(table(("bone", "solved (mm)", "true (mm)", "error (mm)", "error (%)"),
                           [(b, _num(v["solved_mm"], 1), _num(v["true_mm"], 1), _num(v["error_mm"]),
                             _num(v["error_pct"])) for b, v in bones.items()], "bone lengths against the truth"))
    parts.append("</div>")
    per_scan = dict(report.residual_scan_mm)
    outliers, under, held = (_by_scan(entries) for entries in (report.outliers, report.underdetermined, report.held))
    parts.append(table(("scan", "data set", "residual RMS (mm)", "outliers (label:distance)", "underdetermined",
                        "held for the skeleton"),
                       [(s, datasets.get(s, ""), _num(v), ", ".join(outliers.get(s, [])),
                         ", ".join(under.get(s, [])), ", ".join(held.get(s, []))) for s, v in per_scan.items()],
                       "marker residual per scan", numeric=(False, False, True, False, False, False)))
    return "".join(parts)


def _template(ctx: _Context) -> str:
    from pipeline.stages.template import summary_rows

    if not ctx.layout.cage_layer.is_file():
        return not_run("the template stage (posable template ASSET)")
    return table(("template", ""), summary_rows(ctx.layout), numeric=(False, False))


def _displacement(ctx: _Context) -> str:
    from pipeline.stages.displace import read_examples

    layout = ctx.layout
    if not layout.examples_layer.is_file():
        return not_run("the displace stage (posable displace ASSET)")
    examples = read_examples(layout)
    truth = ctx.metrics.get("displacement", {})
    per_scan = truth.get("per_scan", {})
    measured = bool(per_scan)
    rows = []
    for ex in examples:
        texture = layout.displacement_texture(ex["scan"])
        row: list[object] = [ex["scan"], ex["dataset"], f"{100 * ex['coverage']:.1f} %", ex["level"],
                             link(texture, ctx.out_dir) if texture.is_file() else "missing"]
        if measured:
            t = per_scan.get(ex["scan"], {})
            row += [_num(t.get(k)) for k in ("measured_mean_mm", "measured_p95_mm", "filled_mean_mm", "filled_p95_mm",
                                             "filled_max_mm")]
        rows.append(row)
    coverage = [ex["coverage"] for ex in examples]
    parts = ['<div class="tables">']
    if coverage:
        parts.append(table(("coverage", ""), [("examples", len(coverage)),
                                              ("mean", f"{100 * sum(coverage) / len(coverage):.1f} %"),
                                              ("min", f"{100 * min(coverage):.1f} %")]))
    parts += [_truth_rows(ctx, "displacement"), "</div>"]
    headers = ["scan", "data set", "coverage (measured samples)", "level", "atlas"]
    numeric = [False, False, True, True, False]
    if measured:
        headers += ["measured error mean (mm)", "measured p95 (mm)", "filled error mean (mm)", "filled p95 (mm)",
                    "filled max (mm)"]
        numeric += [True] * 5
    parts.append(table(headers, rows, "coverage per scan" + ("; errors against the true surface" if measured else ""),
                       numeric=numeric))
    per_part = truth.get("per_part", {})
    if per_part:
        def read(v: dict[str, Any]) -> str:
            return "-" if v.get("read_share") is None else f"{100 * v['read_share']:.1f} %"

        parts.append(table(("part", "coverage", "read by the body", "measured error mean (mm)",
                            "filled error mean (mm)", "share of the filled error"),
                           [(p, f"{100 * v['coverage']:.1f} %", read(v), _num(v["measured_mean_mm"]),
                             _num(v["filled_mean_mm"]), f"{100 * v['filled_error_share']:.1f} %")
                            for p, v in per_part.items()],
                           "per part of the body (pooled over the examples; the errors where the body reads them)"))
    return "".join(parts)


METHOD_ORDER = ("template", "static", "nearest", "knn", "rbf")


def _methods(stats: dict[str, dict[str, float]]) -> list[str]:
    return [m for m in METHOD_ORDER if m in stats] + [m for m in stats if m not in METHOD_ORDER]


def _interpolation(ctx: _Context) -> str:
    layout = ctx.layout
    if not layout.examples_layer.is_file():
        return not_run("the displace stage (posable displace ASSET): the posable body needs its examples")
    s = ctx.metrics.get("interpolation")
    if not s:
        return _truth_rows(ctx, "interpolation")
    parts = ['<div class="tables">']
    held = s.get("methods", {})
    true = s.get("true_pose", {})
    parts.append(table(("method", "mean (mm)", "p95 (mm)", "max (mm)", "mean at the true pose (mm)"),
                       [(m, _num(held[m]["mean_mm"]), _num(held[m]["p95_mm"]), _num(held[m]["max_mm"], 1),
                         _num(true.get(m, {}).get("mean_mm"))) for m in _methods(held)],
                       f"held-out poses ({s.get('poses', '?')}, solved by IK from their markers, "
                       f"marker RMS {_num(s.get('ik_rms_mm'))} mm)"))
    loo = s.get("loo", {})
    lm = loo.get("methods", {})
    if lm:
        rows = [(m, _num(lm[m]["mean_mm"]), _num(lm[m]["p95_mm"]), _num(lm[m]["max_mm"], 1)) for m in _methods(lm)]
        for label, key in (("knn, itself included", "self"), ("knn, itself included, IK pose", "ik_pose")):
            if key in loo:
                rows.append((label, _num(loo[key]["mean_mm"]), _num(loo[key]["p95_mm"]), _num(loo[key]["max_mm"], 1)))
        parts.append(table(("method", "mean (mm)", "p95 (mm)", "max (mm)"), rows,
                           f"leave-one-out over {loo.get('scans', '?')} examples"))
    parts.append("</div>")
    regions = s.get("regions", {})
    if regions:
        methods = _methods(next(iter(regions.values())))
        parts.append(table(("region", *(f"{m} mean / p95 (mm)" for m in methods)),
                           [(r, *(f"{_num(v[m]['mean_mm'])} / {_num(v[m]['p95_mm'])}" for m in methods))
                            for r, v in regions.items()], "held-out poses per region"))
    per_pose = s.get("per_pose", {})
    if per_pose:
        methods = _methods(next(iter(per_pose.values())))
        parts.append(table(("held-out pose", *(f"{m} mean (mm)" for m in methods)),
                           [(p, *(_num(v[m]) for m in methods)) for p, v in per_pose.items()], "per held-out pose"))
    dropped = {k: v for k, v in s.get("dropped", {}).items() if v}
    parts.append(note(f"level {s.get('level', '?')} ({s.get('samples', '?')} samples), {s.get('examples', '?')} "
                      f"examples, blend {s.get('blend', '?')}, k = {s.get('k', '?')}" +
                      (f"; examples left out for underdetermined joints: {dropped}" if dropped else "")))
    return "".join(parts)


def _pictures(ctx: _Context) -> str:
    parts = []
    for p in ctx.pictures:
        title = p.figure.title.format(**{"scan": "", "take": "", **p.fields}) if p.figure.key != "other" else p.name
        caption = p.figure.caption.format(**{"scan": "", "take": "", **p.fields})
        if p.fields.get("scan"):
            title += f" ({p.fields['scan']})"
        if p.file is None:
            why = f'<p class="error">{esc(p.reason)}</p>' if p.failed else not_run(p.reason)
            parts.append(f'<figure class="missing"><figcaption><b>{esc(title)}</b></figcaption>{why}</figure>\n')
            continue
        size = f' width="{p.size[0]}" height="{p.size[1]}"' if p.size else ""
        parts.append(f'<figure id="fig-{esc(p.figure.key)}"><img src="{esc(urllib.parse.quote(p.file))}" '
                     f'alt="{esc(title)}"{size}><figcaption><b>{esc(title)}</b>{esc(caption)}</figcaption>'
                     f"</figure>\n")
    return "".join(parts) or not_run("no pictures")


SECTIONS: tuple[tuple[str, str, Callable[[_Context], str]], ...] = (
    ("summary", "What this is", _summary),
    ("markers", "Markers", _markers),
    ("solve", "Solve", _solve),
    ("template", "Template", _template),
    ("displacement", "Displacement", _displacement),
    ("interpolation", "Interpolation", _interpolation),
    ("pictures", "Pictures", _pictures),
)


def _section(ctx: _Context, key: str, title: str, body: Callable[[_Context], str]) -> str:
    try:
        inner = body(ctx)
    except InputError as exc:
        inner = not_run(str(exc))
    except Exception as exc:  # one unreadable section must not take the page down
        log.warning("report: section %s failed: %s", key, exc, exc_info=True)
        inner = f'<p class="error">this section could not be written: {esc(type(exc).__name__)}: {esc(exc)}</p>'
    return f'<section id="{esc(key)}"><h2>{esc(title)}</h2>\n{inner}</section>\n'


def render_page(ctx: _Context) -> str:
    """The whole page as a string."""
    title = f"posable report: {ctx.session.name if ctx.session is not None else ctx.layout.root.name}"
    asset = ctx.layout.asset_layer
    top = (f"the delivered asset: {link(asset, ctx.out_dir, 'asset.usda')}" if asset.is_file()
           else "the delivered asset: asset.usda not written yet (compose not run)")
    nav = "".join(f'<a href="#{esc(k)}">{esc(t)}</a>' for k, t, _ in SECTIONS)
    body = "".join(_section(ctx, k, t, f) for k, t, f in SECTIONS)
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n<title>{esc(title)}</title>\n'
            f"<style>{STYLE}</style>\n</head>\n<body>\n<header><h1>{esc(title)}</h1>\n"
            f"<p>Allen, Curless, Popović 2002, <i>Articulated Body Deformation from Range Scan Data</i>, "
            f"rebuilt from this asset: {esc(ctx.layout.root)}</p>\n<p>{top}</p></header>\n"
            f"<nav>{nav}</nav>\n<main>\n{body}</main>\n</body>\n</html>\n")


# --------------------------------------------------------------------------------------------
# entry point


def write_report(asset_dir: Path, out_dir: str | Path, truth_dir: Path | None = None, metrics: dict | None = None,
                 pictures_dir: Path | None = None, force: bool = False) -> Path:
    """Write the report of the asset ``asset_dir`` into ``out_dir``; returns ``out_dir/index.html``.

    ``truth_dir``: a virtual session's truth folder (default: the session's ``truth/`` when it has one);
    ``metrics``: :func:`pipeline.metrics.evaluate`'s result (computed here from ``truth_dir`` when None and a
    truth is known; the interpolation section takes a minute or more); ``pictures_dir``: a folder of pictures
    already drawn (the demo's ``pictures/``), copied into ``out_dir/pictures/``; when None, the pictures are drawn
    here into ``out_dir/pictures/``. Every file is written atomically (index.html last), so a reader sees the
    old page or the new one; files already in ``out_dir`` are left alone. ``out_dir`` must be new, empty or a
    report's (its ``.posable-report`` record); a folder of other files is refused unless ``force``.
    """
    from pipeline.session import load_session

    layout, session_dir = open_asset(asset_dir)
    out_dir = checked_output_folder(out_dir, is_claimed_by("report"), "a posable report", force)
    session, session_error = None, ""
    try:
        session = load_session(session_dir)
    except InputError as exc:
        session_error = str(exc)
    if truth_dir is None and session is not None and (session.truth_dir / "truth.json").is_file():
        truth_dir = session.truth_dir
    elif truth_dir is not None and not (Path(truth_dir) / "truth.json").is_file():
        raise InputError(truth_dir, "not a truth folder (no truth.json); only virtual sessions have truth")
    truth_dir = Path(truth_dir).resolve() if truth_dir is not None else None
    if metrics is None and truth_dir is not None and session is not None:
        from pipeline.metrics import measure

        metrics = measure(layout, session, truth_dir)
    claim_folder(out_dir, "report")
    target = out_dir / PICTURES_FOLDER
    if pictures_dir is None:
        # Drawn into a fresh folder first, so a picture left in pictures/ by an earlier report never stands in for
        # one that could not be drawn this time.
        with tempfile.TemporaryDirectory(prefix=".pictures.tmp-", dir=out_dir) as drawn:
            failed = _render_pictures(layout, session, truth_dir, Path(drawn))
            pictures = _collect_pictures(Path(drawn), target, layout, failed, rendered=True)
    else:
        pictures = _collect_pictures(Path(pictures_dir).resolve(), target, layout, {}, rendered=False)
    ctx = _Context(layout, out_dir, session, session_dir, session_error, truth_dir, dict(metrics or {}), pictures)
    index = out_dir / "index.html"
    write_text_atomically(index, render_page(ctx))
    return index
