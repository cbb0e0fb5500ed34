"""``posable demo``: the newcomer's first run, on the built-in virtual subject.

Writes into ``OUT/``: ``session/`` (a quick virtual session), ``asset/`` (every stage, the composed
``asset.usda`` and two bakes of the session's motion take, from its BVH into ``anim/<take>/shot.usda`` and from
its TRC markers into ``anim/<take>_trc/``), ``metrics.json``,
``pictures/`` and ``report/index.html``. Each step prints what it did; the end prints the metrics table
and the paths.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from pipeline.asset import checked_output_folder, claim_folder, is_claimed_by, open_asset, write_text_atomically
from pipeline.builder import build
from pipeline.executor import make_executor
from pipeline.formats.images import write_png
from pipeline.metrics import measure, metrics_table
from pipeline.pictures.body import body_pictures
from pipeline.pictures.cage import cage_picture
from pipeline.pictures.displacement import displacement_pictures
from pipeline.pictures.report import write_report
from pipeline.pictures.scans import session_pictures
from pipeline.pictures.take import take_contact_sheet
from pipeline.session import load_session
from pipeline.stages.bake import BakeOptions, bake
from pipeline.synth.motion import TAKE
from pipeline.synth.session import synthesize

TAKE_MARKERS = f"{TAKE}_trc"
"""The same take baked from its marker trajectories (IK) instead of its BVH joint angles."""


def run_demo(out: str | Path, workers: int | str | None = "auto", console: Console | None = None,
             force: bool = False) -> dict[str, Path]:
    """Run the demo into ``out``; returns the paths it wrote (session, asset, pictures). ``out`` must be new, empty
    or a demo's (its ``.posable-demo`` record); a folder of other files is refused unless ``force``."""
    console = console or Console()
    out = checked_output_folder(out, is_claimed_by("demo"), "a posable demo", force)
    claim_folder(out, "demo")
    session, asset, pictures = out / "session", out / "asset", out / "pictures"
    timings = Table(title="posable demo")
    timings.add_column("step")
    timings.add_column("result")
    timings.add_column("seconds", justify="right")

    started = time.perf_counter()
    console.rule("[bold]1. virtual scanning session (posable synth --preset quick)")
    summary = synthesize(session, "quick", seed=0, executor=make_executor(workers))
    points = list(summary["points_per_scan"].values())
    timings.add_row("synth", f"{summary['scans']} scans, {summary['markers']} markers, "
                    f"{min(points)}-{max(points)} points per scan", f"{time.perf_counter() - started:.1f}")

    for report in build(session, asset, workers=workers):
        console.rule(f"[bold]{report.stage}")
        console.print(report.summary)
        timings.add_row(report.stage, report.summary, f"{report.seconds:.1f}")

    step = time.perf_counter()
    console.rule(f"[bold]bake the motion take {TAKE} (BVH, retargeted)")
    baked = bake(asset, session / "motion" / f"{TAKE}.bvh", BakeOptions(TAKE), make_executor(workers))
    timings.add_row("bake", f"{len(baked.chunks)} chunks -> anim/{TAKE}/shot.usda", f"{time.perf_counter() - step:.1f}")
    step = time.perf_counter()
    console.rule(f"[bold]bake the same take from its markers (TRC, IK with the solved kinematics) as {TAKE_MARKERS}")
    baked = bake(asset, session / "motion" / f"{TAKE}.trc", BakeOptions(TAKE_MARKERS), make_executor(workers))
    timings.add_row("bake", f"{len(baked.chunks)} chunks -> anim/{TAKE_MARKERS}/shot.usda",
                    f"{time.perf_counter() - step:.1f}")

    step = time.perf_counter()
    console.rule("[bold]evaluate against the truth")
    layout, _ = open_asset(asset)
    metrics = measure(layout, load_session(session), session / "truth")
    write_text_atomically(out / "metrics.json", json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    timings.add_row("evaluate", "metrics.json", f"{time.perf_counter() - step:.1f}")

    step = time.perf_counter()
    console.rule("[bold]pictures")
    written = session_pictures(session, pictures)
    if layout.cage_layer.is_file():
        write_png(pictures / "cage.png", cage_picture(asset, "reference", "front", 900))
        written.append(pictures / "cage.png")
    write_png(pictures / f"take_{TAKE}.png", take_contact_sheet(asset, TAKE))
    written.append(pictures / f"take_{TAKE}.png")
    if layout.examples_layer.is_file():
        written += displacement_pictures(asset, pictures)
        written += body_pictures(asset, pictures, session / "truth")
    timings.add_row("pictures", ", ".join(p.name for p in written), f"{time.perf_counter() - step:.1f}")

    step = time.perf_counter()
    console.rule("[bold]report")
    report = write_report(asset, out / "report", session / "truth", metrics, pictures)
    timings.add_row("report", str(report.relative_to(out)), f"{time.perf_counter() - step:.1f}")

    console.print(timings)
    console.print(metrics_table(metrics))
    console.print(f"session:  {session}\nasset:    {asset / 'asset.usda'}\n"
                  f"shot:     {asset / 'anim' / TAKE / 'shot.usda'}\nmetrics:  {out / 'metrics.json'}\n"
                  f"pictures: {pictures}\nreport:   {report}")
    return {"session": session, "asset": asset, "pictures": pictures, "metrics": out / "metrics.json",
            "report": report}
