"""Bone-length and joint-centre errors of the solve over the virtual morphs of docs/solve-accuracy.md.

Each quick session (seed and MakeHuman morph below) is synthesised and taken through ingest and markers once
(kept under WORK), then its labelled markers are solved with each loss asked for, in memory, and measured
against the session's true joint centres (reference pose):

    .venv/bin/python tools/solve_sweep.py WORK [--loss none --loss cauchy] [--scale MM] [--hold MM] [--session s3 ...]
    .venv/bin/python tools/solve_sweep.py WORK --extra paper=build/paper   # an already built session too

Per session and loss: each bone's signed error (mm, %), the left shoulder centre's error (x lateral, mm), the
solved midline's x error, each joint centre's distance to the truth, the residual RMS, and the worst bone.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

from pipeline.stages.solve import SolveConfig

SESSIONS = {
    "s0": (0, None), "s1": (1, None), "s2": (2, None), "mw": (0, "muscle=0.8,weight=0.3"),
    "s3": (3, "gender=0,height=0.3"), "s4": (4, "gender=1,height=0.7"),
    "s5": (5, None), "s6": (6, "gender=1,muscle=0.7"), "s7": (7, "gender=0,weight=0.7"),
    "s8": (8, "gender=1,height=0.9"),
}
"""Name -> (seed, morph): the sessions of docs/solve-accuracy.md's tables."""

CENTRES = (("l_clavicle", "clavicle.L"), ("l_shoulder", "upperarm01.L"), ("l_elbow", "lowerarm01.L"),
           ("l_wrist", "wrist.L"))


def prepared(work: Path, name: str) -> Path:
    """``work/name``, holding ``session/`` and an ``asset/`` through ingest and markers (made if missing)."""
    from pipeline.builder import build

    seed, morph = SESSIONS[name]
    session = work / name / "session"
    if not (session / "session.toml").is_file():
        command = [sys.executable, "-m", "pipeline.cli", "synth", str(session), "--preset", "quick", "--seed",
                   str(seed), "--workers", "2", *(["--morph", morph] if morph else [])]
        subprocess.run(command, check=True)
    build(session, work / name / "asset", workers=2, stages=("ingest", "markers"))
    return work / name


def measured(folder: Path, robust: str | None, scale: float | None, hold: float | None = None) -> dict:
    """The solve of ``folder``'s labelled markers with one loss (and ``hold``, ``SolveOptions.hold_tolerance`` in
    metres), against its truth (mm and %)."""
    from pipeline.asset import checked_layout
    from pipeline.core.posesolve import SolveOptions, solve
    from pipeline.metrics.solve import bone_errors
    from pipeline.metrics.truth import scan_truth, truth_index
    from pipeline.session import load_session
    from pipeline.specs.skeleton import SKELETON_TEMPLATE, load_skeleton
    from pipeline.stages.solve import read_observations

    session = load_session(folder / "session")
    obs, _ = read_observations(session, checked_layout(folder / "asset", session.root))
    spec = load_skeleton(SKELETON_TEMPLATE, dict(zip(obs.labels, obs.joints, strict=True)))
    result = solve(spec, obs, SolveOptions(robust=robust, robust_scale=scale, underdetermined="allow",
                                           hold_tolerance=hold))
    truth_dir = folder / "session" / "truth"
    true = dict(zip(truth_index(truth_dir)["joint_names"], scan_truth(truth_dir, session.reference_scan)[
        "joint_centres"], strict=True))
    solved = dict(zip(result.joints, result.frames[obs.reference][:, :3, 3], strict=True))
    bones = {name: (b["solved_mm"] - b["true_mm"], (b["solved_mm"] - b["true_mm"]) / b["true_mm"] * 100)
             for name, b in bone_errors(solved, true).items()}
    midline = (solved["l_shoulder"] + solved["r_shoulder"] - true["upperarm01.L"] - true["upperarm01.R"]) / 2
    return {"bones": bones, "shoulder_x_mm": (solved["l_shoulder"] - true["upperarm01.L"])[0] * 1000,
            "midline_x_mm": midline[0] * 1000, "rms_mm": result.rms * 1000,
            "centres_mm": {j: float(np.linalg.norm(solved[j] - true[t]) * 1000) for j, t in CENTRES},
            "worst_pct": max(abs(pct) for _, pct in bones.values())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("work", type=Path)
    parser.add_argument("--loss", action="append", choices=("none", "cauchy", "soft_l1", "huber", "arctan"))
    parser.add_argument("--scale", type=float, help="the robust loss's scale, mm (default: the least-squares RMS)")
    parser.add_argument("--hold", type=float, default=SolveConfig().hold_mm, metavar="MM",
                        help="hold the rotations the markers do not need (mm; 0: off; default: the solve stage's)")
    parser.add_argument("--session", action="append", choices=tuple(SESSIONS))
    parser.add_argument("--extra", action="append", default=[], metavar="NAME=FOLDER",
                        help="a built session folder (session/ and asset/) to measure too")
    args = parser.parse_args()
    folders = {name: prepared(args.work, name) for name in args.session or SESSIONS}
    folders |= {e.split("=", 1)[0]: Path(e.split("=", 1)[1]) for e in args.extra}
    for loss in args.loss or ["none", "cauchy"]:
        worst = []
        for name, folder in folders.items():
            m = measured(folder, None if loss == "none" else loss, args.scale / 1000 if args.scale else None,
                         args.hold / 1000 if args.hold else None)
            worst.append(m["worst_pct"])
            print(f"{loss:7s} {name:6s} " + " ".join(f"{b} {mm:+.1f} mm ({pct:+.2f} %)" for b, (mm, pct)
                                                   in m["bones"].items())
                  + f" | shoulder x {m['shoulder_x_mm']:+.1f}, midline x {m['midline_x_mm']:+.1f} | centres "
                  + " ".join(f"{j} {d:.1f}" for j, d in m["centres_mm"].items()) + f" | rms {m['rms_mm']:.2f}",
                  flush=True)
        print(f"{loss}: worst bone {max(worst):.2f} %, mean of the worst {np.mean(worst):.2f} %")


if __name__ == "__main__":
    main()
