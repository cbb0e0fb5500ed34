"""Benchmark of eq. 3's solve (§3.3): block-sparse Levenberg-Marquardt against the paper's L-BFGS-B.

``run(session_dir)`` solves a virtual session's true visible marker positions (``truth/``; markers
never seen are left out) three ways, in one process on the same machine: ``lm`` (the default),
``lbfgsb`` (L-BFGS-B with the analytic gradient, the paper's method) and ``lbfgsb-fd`` (L-BFGS-B
with finite-difference gradients, cut off after ``fd_seconds``), ``lm_cauchy``, LM with the solve
stage's default loss (Cauchy at the least-squares RMS, which refines the least-squares fit), and ``lm_stage``, the
stage's whole default solve (that loss, the markerset's mirror pairs, the rotations the markers do not need held
while the skeleton is solved, and the skin blend weights solved last).
Keys ``solve.lm.seconds``, ``solve.lbfgsb.seconds`` and ``solve.speedup_vs_lbfgsb`` are the project's stable ones
(docs/design.md, "Benchmarks and their stable keys"); ``solve.lbfgsb.cost_ratio`` is L-BFGS-B's final cost over LM's
(>= 1: LM got at least as low).

    python -m benchmarks.bench_solve SESSION [--fd-seconds 120] [--lbfgsb-seconds S] [--lm-only] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.posesolve import MarkerObservations, SolveOptions, SolveResult, solve
from pipeline.session import load_markerset
from pipeline.specs.skeleton import load_skeleton
from pipeline.stages.solve import SolveConfig


def truth_observations(session_dir: str | os.PathLike[str], pairs: bool = False) -> MarkerObservations:
    """The true positions of the markers visible in each scan of a virtual session (NaN elsewhere),
    reference scan first; markers never visible are dropped (the solve rejects them). ``pairs``: with the
    markerset's mirror pairs."""
    root = Path(session_dir)
    truth = json.loads((root / "truth" / "truth.json").read_text())
    markerset = load_markerset(root / "markerset.toml")
    joint_of = {m.label: m.joint for m in markerset.markers}
    scans = ["reference", *(s for s in truth["scans"] if s != "reference")]
    positions = []
    for scan in scans:
        with np.load(root / "truth" / "scans" / f"{scan}.npz") as data:
            positions.append(np.where(data["marker_visible"][:, None], data["markers"], np.nan))
    stacked = np.array(positions)
    keep = np.isfinite(stacked[..., 0]).any(axis=0)
    labels = tuple(label for label, k in zip(truth["marker_labels"], keep, strict=True) if k)
    index = {label: m for m, label in enumerate(labels)}
    mirrored = tuple((index[a], index[b]) for a, b in markerset.mirror_pairs if pairs and a in index and b in index)
    return MarkerObservations(tuple(scans), tuple(truth["scans"][s]["dataset"] for s in scans), labels,
                              tuple(joint_of[label] for label in labels), stacked[:, keep], 0, mirrored)


def _figures(prefix: str, result: SolveResult) -> dict[str, Any]:
    return {f"{prefix}.seconds": round(result.seconds, 3), f"{prefix}.rms_mm": round(result.rms * 1000, 4),
            f"{prefix}.cost": result.cost, f"{prefix}.iterations": result.iterations,
            f"{prefix}.converged": result.converged}


def run(session_dir: str | os.PathLike[str], fd_seconds: float = 120.0,
        lbfgsb_seconds: float | None = None, lm_only: bool = False) -> dict[str, Any]:
    """Time the three minimisers on one session; returns the figures (seconds, residuals, ratios).

    ``lbfgsb_seconds`` cuts L-BFGS-B off (None: run to convergence, about 6 minutes on the quick
    session on 2 cores); a cut-off run reports ``converged`` false, and its speedup is a lower bound.
    ``lm_only``: the LM solves alone (``lm``, ``lm_cauchy``, ``lm_stage``), without the L-BFGS-B baselines.
    """
    obs = truth_observations(session_dir)
    spec = load_skeleton(markers=dict(zip(obs.labels, obs.joints, strict=True)))
    # Scans where the hand is nearly hidden are solved anyway, as the solve stage does.
    lm = solve(spec, obs, SolveOptions(method="lm", underdetermined="allow"))
    lm_cauchy = solve(spec, obs, SolveOptions(method="lm", robust="cauchy", underdetermined="allow"))
    lm_stage = solve(spec, truth_observations(session_dir, pairs=True), SolveConfig().options())
    out: dict[str, Any] = {
        "solve.session": str(Path(session_dir).resolve()), "solve.scans": len(obs.scans),
        "solve.markers": len(obs.labels), "solve.observations": int(np.isfinite(obs.positions[..., 0]).sum()),
        "solve.machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} CPUs".strip(),
    }
    out |= _figures("solve.lm", lm) | _figures("solve.lm_cauchy", lm_cauchy) | _figures("solve.lm_stage", lm_stage)
    for key, result in (("lm_cauchy", lm_cauchy), ("lm_stage", lm_stage)):  # each beside this process's own LM
        out[f"solve.{key}.lm_seconds"] = round(lm.seconds, 3)
        out[f"solve.{key}.seconds_vs_lm"] = round(result.seconds / lm.seconds, 2)
    if lm_only:
        return out
    lbfgsb = solve(spec, obs, SolveOptions(method="lbfgsb", underdetermined="allow", max_seconds=lbfgsb_seconds))
    fd = solve(spec, obs, SolveOptions(method="lbfgsb-fd", underdetermined="allow", max_seconds=fd_seconds))
    out |= _figures("solve.lbfgsb", lbfgsb) | _figures("solve.lbfgsb_fd", fd)
    out["solve.speedup_vs_lbfgsb"] = round(lbfgsb.seconds / lm.seconds, 2)
    out["solve.lbfgsb.cost_ratio"] = lbfgsb.cost / lm.cost
    out["solve.speedup_vs_lbfgsb_fd"] = round(fd.seconds / lm.seconds, 2)  # a lower bound when fd was cut off
    out["solve.lbfgsb_fd.cost_ratio"] = fd.cost / lm.cost
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("session")
    parser.add_argument("--fd-seconds", type=float, default=120.0)
    parser.add_argument("--lbfgsb-seconds", type=float, default=None)
    parser.add_argument("--lm-only", action="store_true", help="the LM solves alone, without the L-BFGS-B baselines")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    figures = run(args.session, args.fd_seconds, args.lbfgsb_seconds, args.lm_only)
    text = json.dumps(figures, indent=1)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
