"""The ``posable`` command line: one subcommand per stage (docs/design.md, "Command line").

Exit status: 0 success, 1 internal error, 2 bad input (one line naming the file and what is
wrong, no traceback), 3 the asset is busy with another posable run.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from rich.console import Console
from rich.table import Table

from pipeline import __version__
from pipeline.errors import BusyError, InputError

console = Console(stderr=False, highlight=False, soft_wrap=True)
log = logging.getLogger("posable")

Handler = Callable[[argparse.Namespace], int]


# --------------------------------------------------------------------------------------------
# subcommands


def cmd_synth(args: argparse.Namespace) -> int:
    from pipeline.executor import make_executor
    from pipeline.synth.session import synthesize
    from pipeline.synth.subject import parse_morph

    morph = parse_morph(args.morph) if args.morph else {}
    started = time.perf_counter()
    summary = synthesize(args.session, args.preset, args.seed, morph, make_executor(args.workers), force=args.force,
                         frame=args.export)
    seconds = time.perf_counter() - started
    points = list(summary["points_per_scan"].values())
    table = Table(title=f"virtual session {summary['root']}")
    for column in ("preset", "scans", "held-out poses", "markers", "points per scan (min / median / max)", "seconds"):
        table.add_column(column)
    table.add_row(summary["preset"], str(summary["scans"]), str(summary["heldout"]), str(summary["markers"]),
                  f"{min(points)} / {sorted(points)[len(points) // 2]} / {max(points)}", f"{seconds:.1f}")
    console.print(table)
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from pipeline.asset import checked_name, checked_output_file
    from pipeline.formats.images import is_posable_png
    from pipeline.pictures.scans import render_request

    for option in ("scan", "truth", "take"):
        if getattr(args, option) is not None:
            checked_name(getattr(args, option), f"--{option}")
    args.out = checked_output_file(args.out, is_posable_png, "a picture posable wrote", args.force)
    if args.take:
        from pipeline.formats.images import write_png
        from pipeline.pictures.take import take_contact_sheet
        from pipeline.stages.bake import parse_frames

        frames = None
        if args.frames:
            a, b = parse_frames(args.frames)
            frames = list(range(a, b + 1)) if b - a + 1 <= args.count else None
            if frames is None:
                from pipeline.pictures.take import pick_frames

                frames = pick_frames(a, b, args.count)
        write_png(Path(args.out), take_contact_sheet(Path(args.source), args.take, frames, args.count))
        console.print(f"wrote {args.out}")
        return 0
    if args.cage:
        from pipeline.errors import InputError
        from pipeline.formats.images import write_png
        from pipeline.pictures.cage import cage_picture

        if not args.scan:
            raise InputError("--cage", "name the scan to draw the cage over with --scan NAME")
        write_png(Path(args.out), cage_picture(Path(args.source), args.scan, args.view, args.width))
        console.print(f"wrote {args.out}")
        return 0
    written = render_request(Path(args.source), Path(args.out), scan=args.scan, truth=args.truth,
                             view=args.view, width=args.width, markers=not args.no_markers)
    console.print(f"wrote {written}")
    return 0


def _executor(args: argparse.Namespace):
    """The executor of ``--workers`` and ``--scheduler`` (a Dask cluster is started only when work needs it; a
    local one keeps its scratch space inside the asset folder, and removes it when done)."""
    from pipeline.executor import make_executor

    asset = getattr(args, "asset", None)
    return make_executor(getattr(args, "workers", None), getattr(args, "scheduler", None),
                         scratch=Path(asset).resolve() if asset else None)


def cmd_build(args: argparse.Namespace) -> int:
    from pipeline.builder import build
    from pipeline.executor import close_executor

    executor = _executor(args)
    try:
        reports = build(args.session, args.asset, workers=executor, wait=args.wait, force=args.force)
    finally:
        close_executor(executor)
    for report in reports:
        console.print(f"{report.stage:10s} {report.status:8s} {report.summary}")
    return 0


def _run_one_stage(args: argparse.Namespace, stage: str, config=None):
    from pipeline.asset import open_asset
    from pipeline.builder import build
    from pipeline.executor import close_executor

    layout, session_dir = open_asset(args.asset)
    executor = _executor(args)
    try:
        (report,) = build(session_dir, layout.root, workers=executor, wait=args.wait,
                          stages=(stage,), configs={stage: config} if config is not None else None)
    finally:
        close_executor(executor)
    console.print(f"{report.stage} {report.status}: {report.summary} ({report.seconds:.1f} s)")
    return layout, session_dir


def cmd_ingest(args: argparse.Namespace) -> int:
    _run_one_stage(args, "ingest")
    return 0


def cmd_markers(args: argparse.Namespace) -> int:
    from pipeline.session import load_session
    from pipeline.usd.markers import read_markers

    layout, session_dir = _run_one_stage(args, "markers")
    session = load_session(session_dir)
    table = Table(title="markers per scan")
    for column in ("scan", "data set", "found", "labelled", "doubtful", "unlabelled", "missing"):
        table.add_column(column, justify="left" if column in ("scan", "data set") else "right")
    for scan in session.scans:
        records = read_markers(layout.markers_layer(scan.name))
        status = [r.status for r in records]
        painted = len(session.markerset.for_dataset(scan.dataset))
        table.add_row(scan.name, scan.dataset, str(len(records)), str(status.count("labelled")),
                      str(status.count("doubtful")), str(status.count("unlabelled")),
                      str(painted - status.count("labelled")))
    console.print(table)
    return 0


def cmd_template(args: argparse.Namespace) -> int:
    from pipeline.stages.template import summary_rows

    layout, _ = _run_one_stage(args, "template")
    table = Table(title="template: the skeleton-driven Catmull-Clark cage")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for name, value in summary_rows(layout):
        table.add_row(name, value)
    console.print(table)
    return 0


def cmd_displace(args: argparse.Namespace) -> int:
    from pipeline.stages.displace import read_examples

    layout, _ = _run_one_stage(args, "displace")
    table = Table(title="displacement examples")
    for column in ("scan", "data set", "coverage", "level", "texture"):
        table.add_column(column)
    for example in read_examples(layout):
        table.add_row(example["scan"], example["dataset"], f"{example['coverage']:.3f}", str(example["level"]),
                      str(example["texture"]))
    console.print(table)
    return 0


def _millimetres_or_off(text: str) -> float:
    """``--hold``'s value: millimetres, zero or more (0: off)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected millimetres, got '{text}'") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected zero (off) or positive millimetres, got {text}")
    return value


def _held_summary(held: list[str]) -> str:
    """``["scan:joint", ...]`` as "joint in N scans, ..." in the order the joints first appear."""
    counts: dict[str, int] = {}
    for pair in held:
        joint = pair.rsplit(":", 1)[1]
        counts[joint] = counts.get(joint, 0) + 1
    return ", ".join(f"{joint} in {n} scan{'s' if n > 1 else ''}" for joint, n in counts.items())


def cmd_solve(args: argparse.Namespace) -> int:
    from pipeline.asset import recorded_seconds
    from pipeline.stages import solve
    from pipeline.usd.skeleton import read_skeleton

    config = solve.SolveConfig(method=args.method, robust=solve.loss_of(args.robust), markers=args.markers,
                               hold_mm=args.hold or None)
    layout, _ = _run_one_stage(args, "solve", config)
    report = read_skeleton(layout.skeleton_layer).report
    table = Table(title=f"solve ({report.method}, robust {report.robust}, {report.markers} markers)")
    for column in ("scan", "residual RMS (mm)"):
        table.add_column(column)
    for scan, value in report.residual_scan_mm.items():
        table.add_row(scan, f"{value:.2f}")
    console.print(table)
    seconds = recorded_seconds(layout, "solve", "seconds")  # posable.json: the layer holds no wall time
    console.print(f"overall RMS {report.rms_mm:.2f} mm, {report.iterations} iterations, "
                  f"{'?' if seconds is None else f'{seconds:.1f}'} s; "
                  f"outliers: {', '.join(report.outliers) or 'none'}; "
                  f"unused markers: {', '.join(report.unused_markers) or 'none'}")
    if report.held:
        console.print(f"held at the reference pose while the skeleton was solved (the markers did not need them, "
                      f"{report.hold_mm:g} mm): "
                      f"{_held_summary(report.held)}")
    if report.blend_by_joint:
        console.print("skin blend weights on the next joints, median (largest): " + ", ".join(
            f"{j} -> {k} {v[0]:.2f} ({v[1]:.2f})" for j, shares in report.blend_by_joint.items()
            for k, v in shares.items()))
    if report.mirror_pairs:
        console.print(f"mirror pairs: {report.mirror_pairs}, asymmetry RMS {report.mirror_asymmetry_mm:.2f} mm")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    import json

    from pipeline.asset import checked_output_file, write_text_atomically
    from pipeline.metrics import evaluate, is_metrics_file, metrics_table

    out = checked_output_file(args.json, is_metrics_file, "figures posable evaluate wrote", args.force) \
        if args.json is not None else None
    result = evaluate(args.asset, args.truth)
    if out is not None:
        write_text_atomically(out, json.dumps(result, indent=2, sort_keys=True) + "\n")
    console.print(metrics_table(result))
    return 0


def _edits(values: Sequence[str]) -> tuple[dict[str, float], float | None]:
    """``--edit KEY=METRES`` values as bone edits, and ``girth=F`` as the girth factor."""
    edits: dict[str, float] = {}
    girth = None
    for item in values:
        key, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = float("nan")
        if not sep or number != number:
            raise InputError(f"--edit {item}", "expected KEY=NUMBER, e.g. forearm_length=-0.06 or girth=1.2")
        if key == "girth":
            girth = number
        else:
            edits[key] = number
    return edits, girth


def cmd_compose(args: argparse.Namespace) -> int:
    from pipeline.stages.compose import ComposeConfig, output_folder

    edits, girth = _edits(args.edit)
    config = ComposeConfig(method=args.method, k=args.k, selection=args.selection, edits=edits, girth=girth,
                           edit_name=args.as_name, usdz=args.usdz)
    layout, _ = _run_one_stage(args, "compose", config)
    console.print(f"asset: {output_folder(layout, config) / 'asset.usda'}")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from pipeline.usd.validation import validate_asset

    target = Path(args.asset)
    if target.is_dir():
        target = target / "asset.usda"
    if not target.is_file():
        raise InputError(target, "missing: run 'posable compose' first, or name a .usda/.usdc/.usdz file")
    findings = validate_asset(target)
    table = Table(title=f"validation of {target}")
    for column in ("severity", "validator", "where", "message"):
        table.add_column(column)
    for f in findings:
        table.add_row(f.severity, f.validator, f.where, f.message)
    errors = sum(f.severity == "error" for f in findings)
    if findings:
        console.print(table)
    console.print(f"{errors} errors, {len(findings) - errors} warnings or notes (usd-core's validators and posable's)")
    return 1 if errors else 0


def cmd_bake(args: argparse.Namespace) -> int:
    from pipeline.executor import close_executor
    from pipeline.stages.bake import BakeOptions, bake, parse_frames

    if args.chunk is not None and args.chunk < 1:
        raise InputError("--chunk", f"expected at least 1 frame per chunk, got {args.chunk}")
    options = BakeOptions(args.take, parse_frames(args.frames) if args.frames else None, args.chunk, args.stitch,
                          args.wait, Path(args.retarget) if args.retarget else None, not args.no_normals)
    executor = _executor(args)
    try:
        report = bake(Path(args.asset), Path(args.motion), options, executor)
    finally:
        close_executor(executor)
    if report.chunks:
        table = Table(title=f"bake {report.take}: {report.folder}")
        for column in ("chunk", "frames", "status", "MB", "seconds"):
            table.add_column(column, justify="left" if column in ("chunk", "status") else "right")
        for c in report.chunks:
            table.add_row(Path(c.path).name, str(c.frames), c.status, f"{c.bytes / 1e6:.1f}",
                          f"{c.seconds:.1f}" if c.status == "baked" else "")
        console.print(table)
    skipped = sum(c.status == "skipped" for c in report.chunks)
    if report.chunks:
        line = (f"{report.frames_baked} frames baked in {report.seconds:.1f} s"
                f" ({report.frames_per_second:.1f} frames/s, {report.scheduler})" if report.frames_baked else
                "nothing to bake")
        console.print(line + (f"; {skipped} chunks up to date" if skipped else ""))
    if report.stitched is not None:
        s = report.stitched
        console.print(f"stitched {len(s.chunks)} chunks, frames {s.first}-{s.last} "
                      f"({'up to date' if s.status == 'skipped' else 'written'}): shot {s.shot}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    import json

    from pipeline.pictures.report import write_report

    metrics = None
    if args.metrics:
        path = Path(args.metrics)
        try:
            metrics = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(path, f"unreadable metrics: {exc}") from None
    index = write_report(Path(args.asset), args.out, Path(args.truth) if args.truth else None, metrics,
                         Path(args.pictures) if args.pictures else None, force=args.force)
    console.print(f"report: {index}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pipeline.demo import run_demo

    run_demo(args.out, workers=args.workers, console=console, force=args.force)
    return 0


# --------------------------------------------------------------------------------------------
# parser


class _Choices(Sequence[str]):
    """An option's choices read from the module that owns them, imported only when argparse first needs them (to
    check a value or to print help), so a command that does not use the option never loads that module."""

    def __init__(self, module: str, name: str, extra: tuple[str, ...] = ()) -> None:
        self._module, self._name, self._extra = module, name, extra
        self._values: tuple[str, ...] | None = None

    def _all(self) -> tuple[str, ...]:
        if self._values is None:
            self._values = (*getattr(importlib.import_module(self._module), self._name), *self._extra)
        return self._values

    def __getitem__(self, index):  # type: ignore[override]
        return self._all()[index]

    def __len__(self) -> int:
        return len(self._all())


def build_parser() -> argparse.ArgumentParser:
    # Choices and defaults are read from the modules that own them (light ones: no kernels are imported here).
    from pipeline.body import BONES, METHODS
    from pipeline.stages.bake import DEFAULT_CHUNK, BakeOptions
    from pipeline.stages.compose import ComposeConfig
    from pipeline.stages.solve import MARKER_MODELS, SolveConfig
    from pipeline.synth.presets import DEFAULT_PRESET, FRAMES, PRESETS

    compose, solve = ComposeConfig(), SolveConfig()
    parser = argparse.ArgumentParser(
        prog="posable",
        description="Range scans of a person in many poses -> a posable USD digital double "
                    "(Allen, Curless, Popovic 2002).",
    )
    parser.add_argument("--version", action="version", version=f"posable {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="log at INFO on stderr: each stage's start and end (status, seconds, summary), "
                             "each per-scan or per-chunk item as it finishes, and the Dask cluster's own log")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, handler: Handler, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(handler=handler)
        return p

    def force(p: argparse.ArgumentParser, what: str) -> None:
        p.add_argument("--force", action="store_true",
                       help=f"write even where {what} holds files posable did not write there (default: refuse, "
                            "exit status 2)")

    def workers(p: argparse.ArgumentParser) -> None:
        p.add_argument("--workers", default="1", metavar="N",
                       help="local worker processes for per-scan work: a number, 'auto' or 'none' (default 1)")

    def scheduler(p: argparse.ArgumentParser, what: str = "per-scan work") -> None:
        p.add_argument("--workers", default=None, metavar="N",
                       help=f"worker processes for {what}: a number, 'auto' or 'none' (default 1; with "
                            "--scheduler local, the LocalCluster's workers, default one per core)")
        p.add_argument("--scheduler", default="none", metavar="none|local|ADDRESS",
                       help=f"where to run {what}: 'none' (this machine, see --workers), 'local' (a Dask "
                            "LocalCluster on 127.0.0.1), or a Dask scheduler address such as tcp://host:8786 "
                            "(workers must see the same paths)")

    p = add("synth", cmd_synth, "Write a virtual scanning session (scans, markers, labels, ground truth).")
    p.add_argument("session", metavar="SESSION", help="folder to write the session into")
    p.add_argument("--preset", choices=tuple(PRESETS), default=DEFAULT_PRESET,
                   help=f"quick: ~30 scans at coarse pitch; paper: Table 1's 96 scans at 5 x 2 mm "
                        f"(default {DEFAULT_PRESET})")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("--morph", default="", metavar="K=V,...",
                   help="body shape, MakeHuman macros in [0, 1], e.g. muscle=0.8,weight=0.3")
    p.add_argument("--export", choices=FRAMES, default=FRAMES[0],
                   help="posable: scans in posable's frame (metres, Y up); studio: as a studio's scanner writes "
                        "them (textured OBJ on a turntable, Z up, millimetres, turned 35 degrees, 1.5 m off the "
                        "origin); truth/ stays in posable's")
    force(p, "SESSION")
    workers(p)

    p = add("build", cmd_build, "Run every stage on a session, incrementally (skips what is up to date).")
    p.add_argument("session", metavar="SESSION")
    p.add_argument("asset", metavar="ASSET")
    p.add_argument("--wait", action="store_true", help="wait for another run on the same asset instead of failing")
    force(p, "ASSET")
    scheduler(p)

    for name, handler, text in (
        ("ingest", cmd_ingest, "Run the ingest stage: the session's scans into USD (asset/scans/*.usdc)."),
        ("markers", cmd_markers, "Run the markers stage (find and label marker dots) and print a table per scan."),
        ("template", cmd_template, "Run the template stage: the skeleton-driven Catmull-Clark cage (section 4.1)."),
        ("displace", cmd_displace, "Run the displace stage: per-scan displacement atlases (EXR) and examples.usda."),
    ):
        p = add(name, handler, text)
        p.add_argument("asset", metavar="ASSET", help="an asset folder made by 'posable build'")
        p.add_argument("--wait", action="store_true", help="wait for another run on the same asset")
        scheduler(p)

    p = add("solve", cmd_solve, "Solve the skeleton, per-scan poses and local marker positions (paper section 3).")
    p.add_argument("asset", metavar="ASSET")
    p.add_argument("--method", choices=_Choices("pipeline.core.posesolve", "METHODS"), default=solve.method,
                   help=f"lm: sparse Levenberg-Marquardt; lbfgsb: the paper's L-BFGS-B; lbfgsb-fd: L-BFGS-B on "
                        f"finite differences (slow, a baseline); default {solve.method}")
    p.add_argument("--robust", choices=_Choices("pipeline.core.posesolve", "ROBUST_LOSSES", extra=("none",)),
                   default=solve.robust or "none",
                   help=f"the loss on each marker's distance, at the least-squares fit's RMS (default "
                        f"{solve.robust or 'none'}: skin that lags its bone and mislabelled markers weigh less); "
                        "none: plain least squares")
    p.add_argument("--markers", choices=MARKER_MODELS, default=solve.markers,
                   help=f"blended: once the skeleton is solved with rigid markers, each marker's skin weights on its "
                        f"joint's parent and children too (dual-quaternion blending), for IK that follows the skin; "
                        f"rigid: the paper's markers (default {solve.markers})")
    p.add_argument("--hold", type=_millimetres_or_off, default=solve.hold_mm or 0.0, metavar="MM",
                   help=f"hold each scan's rotations that its markers do not need at the reference pose: those whose "
                        f"hold adds less than MM RMS at the markers they carry (default {solve.hold_mm or 0:g}; 0: "
                        f"every rotation free)")
    p.add_argument("--wait", action="store_true", help="wait for another run on the same asset")

    p = add("evaluate", cmd_evaluate, "Measure an asset against a virtual session's ground truth.")
    p.add_argument("asset", metavar="ASSET")
    p.add_argument("--truth", metavar="DIR", help="the truth folder (default: the session's truth/)")
    p.add_argument("--json", metavar="FILE", help="also write every figure to FILE as JSON")
    force(p, "--json FILE")

    p = add("bake", cmd_bake, "Bake a take (BVH, TRC or C3D) through the posable body into chunked USD caches, "
                              "value clips and a shot layer (asset/anim/TAKE/).")
    p.add_argument("asset", metavar="ASSET", help="a composed asset folder")
    p.add_argument("motion", metavar="MOTION", help="the take: a .bvh (retargeted), .trc or .c3d (solved by IK)")
    p.add_argument("--take", required=True, metavar="NAME", help="the take's name: asset/anim/NAME/")
    p.add_argument("--frames", metavar="A-B",
                   help="bake only frames A-B, as one chunk (one farm task), and do not stitch")
    p.add_argument("--chunk", type=int, default=BakeOptions.chunk, metavar="N",
                   help=f"frames per chunk layer (default {DEFAULT_CHUNK}; with --frames, the whole range is one "
                        "chunk)")
    p.add_argument("--stitch", action="store_true",
                   help="bake nothing: stitch the chunks that exist into value clips and the shot, or exit 2 "
                        "naming the missing frame ranges")
    p.add_argument("--retarget", metavar="TOML",
                   help="retarget map of a BVH take (default assets_templates/upper_body/retarget_mocap.toml)")
    p.add_argument("--no-normals", action="store_true", help="do not bake the render mesh's normals")
    p.add_argument("--wait", action="store_true", help="wait for another bake of the same take instead of failing")
    scheduler(p, "bake chunks")

    p = add("render", cmd_render, "Render a scan, a true surface, the subject, or frames of a baked take to a PNG "
                                  "(CPU ray casting).")
    p.add_argument("source", metavar="SOURCE",
                   help="a .ply file, a session folder with --scan or --truth, or an asset folder with --take")
    p.add_argument("--take", metavar="NAME", help="SOURCE is an asset: a contact sheet of the baked take NAME")
    p.add_argument("--frames", metavar="A-B", help="with --take: the frames to draw (default the whole take)")
    p.add_argument("--count", type=int, default=8, help="with --take: how many frames (default 8)")
    p.add_argument("--scan", help="name of a scan of the session")
    p.add_argument("--truth", help="name of a scan or held-out pose whose true surface to draw")
    p.add_argument("--view", default="front", help="front, back, left, right or three-quarter")
    p.add_argument("--width", type=int, default=800, help="image width in pixels")
    p.add_argument("--no-markers", action="store_true", help="do not draw the true marker positions")
    p.add_argument("--cage", action="store_true",
                   help="SOURCE is an asset: draw the scan --scan with the posed cage and its limit surface (Fig. 3)")
    p.add_argument("--out", required=True, metavar="PNG")
    force(p, "--out PNG")

    p = add("report", cmd_report, "Write a static HTML report of an asset (DIR/index.html and DIR/pictures/): the "
                                  "session, each stage's tables, the figures against the truth and the paper's "
                                  "pictures.")
    p.add_argument("asset", metavar="ASSET", help="an asset folder made by 'posable build'")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write index.html and pictures/ into")
    p.add_argument("--truth", metavar="DIR",
                   help="a virtual session's truth folder (default: the session's truth/ when it has one); its "
                        "figures are measured as by 'posable evaluate'")
    p.add_argument("--metrics", metavar="JSON",
                   help="figures already measured ('posable evaluate --json FILE') instead of measuring them again")
    p.add_argument("--pictures", metavar="DIR",
                   help="copy the pictures of DIR (e.g. the demo's) instead of drawing them")
    force(p, "--out DIR")

    p = add("compose", cmd_compose, "Compose the delivered USD asset: pose variants baked by k-NN blending "
                                    "(asset.usda, payload.usdc, poses/).")
    p.add_argument("asset", metavar="ASSET")
    p.add_argument("--method", choices=METHODS, default=compose.method,
                   help=f"the pose-space model that bakes every variant (default {compose.method}, the paper's)")
    p.add_argument("-k", type=int, default=compose.k, help=f"neighbours of the k-NN weights (eq. 5; default "
                                                           f"{compose.k})")
    p.add_argument("--selection", default=compose.selection,
                   help=f"the pose variant the asset selects (default {compose.selection})")
    p.add_argument("--edit", action="append", default=[], metavar="KEY=VALUE",
                   help=f"an edited body (paper Fig. 8): BONE_length=METRES added ({', '.join(BONES)}) or "
                        "girth=FACTOR; repeatable; needs --as")
    p.add_argument("--as", dest="as_name", metavar="NAME", help="write the edited body to ASSET/edits/NAME/")
    p.add_argument("--usdz", action="store_true", help="also package the asset as a .usdz (variants kept)")
    p.add_argument("--wait", action="store_true", help="wait for another run on the same asset")

    p = add("validate", cmd_validate, "Validate a composed asset with usd-core's validators and posable's own; "
                                      "exit status 1 on any error.")
    p.add_argument("asset", metavar="ASSET", help="an asset folder (its asset.usda) or a USD file")

    p = add("demo", cmd_demo, "The newcomer's first run: a quick virtual session through every stage there is.")
    p.add_argument("out", nargs="?", default="build/demo", metavar="OUT")
    force(p, "OUT")
    workers(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.handler(args)
    except InputError as exc:
        print(f"posable {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BusyError as exc:
        print(f"posable {args.command}: busy: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"posable {args.command}: interrupted; rerun to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
