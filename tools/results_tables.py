"""Print the tables of docs/results.md from the files they report: ``posable evaluate --json`` of a quick and a
paper session and ``benchmarks/results.json``, so that the page and the files cannot disagree.

    .venv/bin/python tools/results_tables.py QUICK_METRICS.json PAPER_METRICS.json [benchmarks/results.json]

``make results`` writes the paper figures to ``build/paper/metrics.json`` (kept as ``benchmarks/paper_metrics.json``)
and ``make demo`` the quick ones to ``build/demo/metrics.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def _get(d: dict[str, Any], path: str) -> Any:
    for part in path.split("."):
        if not isinstance(d, dict) or part not in d:
            return None
        d = d[part]
    return d


def _f(value: Any, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _signed_pct(bone: dict[str, float] | None) -> str:
    """``(solved - true) / true`` in per cent, signed (``error_pct`` is its magnitude)."""
    if not bone or not bone.get("true_mm"):
        return "-"
    return f"{100.0 * (bone['solved_mm'] - bone['true_mm']) / bone['true_mm']:+.2f}"


def figure_rows(m: dict[str, Any]) -> dict[str, str]:
    """One table cell per figure of one session's evaluate JSON."""
    s, d, i = m.get("solve", {}), m.get("displacement", {}), m.get("interpolation", {})
    bones = s.get("bones", {})
    methods = i.get("methods", {})
    out = {
        "markers recall / precision": f"{_f(_get(m, 'markers.recall'), 4)} / {_f(_get(m, 'markers.precision'), 4)}",
        "marker position error mean / p95 (mm)": f"{_f(_get(m, 'markers.position_error_mm.mean'))} / "
                                                 f"{_f(_get(m, 'markers.position_error_mm.p95'))}",
        "label accuracy (wrong labels)": f"{_f(_get(m, 'markers.label_accuracy'), 4)} "
                                         f"({_get(m, 'markers.wrong_labels')})",
        "labelled / doubtful / unlabelled dots": f"{_get(m, 'markers.labelled')} / {_get(m, 'markers.doubtful')} / "
                                                 f"{_get(m, 'markers.unlabelled')}",
        "solve residual RMS (floor at the true centres) (mm)": f"{_f(s.get('residual_rms_mm'))} "
                                                 f"({_f(_get(s, 'floor.residual_rms_mm'))}: "
                                                 f"{_f(s.get('residual_vs_floor'))}x)",
        "bone length error: upper arm / forearm / shoulder width (%)":
            " / ".join(_signed_pct(bones.get(b)) for b in ("upper_arm", "forearm", "shoulder_width")),
        "bone length error max (mm)": _f(_get(s, "bone_length_error_mm.max")),
        "held-out IK marker RMS (floor) (mm)": f"{_f(s.get('heldout_ik_rms_mm'))} "
                                               f"({_f(_get(s, 'floor.heldout_ik_rms_mm'))})",
        "solve seconds (LM, in the stage)": _f(s.get("seconds"), 1),
        "displacement coverage mean / min": f"{_f(_get(d, 'coverage.mean'), 3)} / {_f(_get(d, 'coverage.min'), 3)}",
        "displaced vs truth where the body reads, measured, mean / p95 (mm)":
            f"{_f(_get(d, 'measured_error_mm.mean'))} / {_f(_get(d, 'measured_error_mm.p95'))}",
        "displaced vs truth where the body reads, filled, mean / p95 (mm)":
            f"{_f(_get(d, 'filled_error_mm.mean'))} / {_f(_get(d, 'filled_error_mm.p95'))}",
        "samples the body reads (share)": _f(d.get("read_share"), 3),
        "examples left out (pose undetermined); filled mean, every sample of every example (mm)":
            f"{len(d.get('excluded', {}))}; {_f(_get(d, 'filled_error_all_mm.mean'))}",
        "held-out poses; IK marker RMS (mm)": f"{i.get('poses')}; {_f(i.get('ik_rms_mm'))}",
    }
    for name in ("knn", "static", "nearest", "template", "rbf"):
        out[f"held-out {name} mean / p95 / max (mm)"] = (
            f"{_f(_get(methods, name + '.mean_mm'))} / {_f(_get(methods, name + '.p95_mm'))} / "
            f"{_f(_get(methods, name + '.max_mm'), 1)}")
    knn, static = _get(methods, "knn.mean_mm"), _get(methods, "static.mean_mm")
    out["knn / static mean"] = _f(knn / static) if knn and static else "-"
    out["leave-one-out knn / static mean (mm)"] = (f"{_f(_get(i, 'loo.methods.knn.mean_mm'))} / "
                                                   f"{_f(_get(i, 'loo.methods.static.mean_mm'))}")
    bake = m.get("bake", {})
    for take, t in sorted(bake.get("takes", {}).items()):
        out[f"baked take {take} vs truth, mean / p95 / max (mm)"] = (
            f"{_f(t.get('mean_mm'))} / {_f(t.get('p95_mm'))} / {_f(t.get('max_mm'), 1)}")
    return out


def figures_table(quick: dict[str, Any], paper: dict[str, Any]) -> str:
    q, p = figure_rows(quick), figure_rows(paper)
    lines = ["| figure | quick (31 scans) | paper (97 scans) |", "|---|---|---|"]
    lines += [f"| {k} | {q.get(k, '-')} | {p.get(k, '-')} |" for k in dict.fromkeys([*q, *p])]
    return "\n".join(lines)


def speeds_table(r: dict[str, Any]) -> str:
    g = lambda path: _get(r, path)  # noqa: E731
    rows = [
        ("`posable synth --preset paper`, 2 workers", f"{_f(g('synth.paper_seconds_2workers'), 0)} s "
         f"({g('synth.scans')} scans)", "serial, 12-scan subset", f"{_f(g('synth.speedup_2workers'))}x"),
        ("ingest + markers, 12 paper scans, 2 workers", f"{_f(g('scans.seconds_per_scan_2workers'))} s/scan",
         f"serial {_f(g('scans.seconds_per_scan_serial'))} s/scan", f"{_f(g('scans.speedup_2workers'))}x"),
        ("Catmull-Clark limit + normals, level 5", f"{_f(g('subdivision.evals_per_second'), 0)} evaluations/s",
         f"OpenSubdiv limit stencils {_f(g('subdivision.opensubdiv_stencil_evals_per_second'), 0)}/s",
         f"{_f(g('subdivision.ratio_vs_opensubdiv'))}x"),
        (f"solve, paper session ({g('solve.scans')} scans, {g('solve.observations')} observations)",
         f"LM {_f(g('solve.lm.seconds'), 1)} s, {_f(g('solve.lm.rms_mm'))} mm",
         f"L-BFGS-B analytic gradient (the paper's), stopped at {_f(g('solve.lbfgsb.seconds'), 0)} s at "
         f"{_f(g('solve.lbfgsb.cost_ratio'), 4)}x the cost", f">= {_f(g('solve.speedup_vs_lbfgsb'), 1)}x"),
        ("solve, same", f"LM {_f(g('solve.lm.seconds'), 1)} s",
         f"L-BFGS-B finite differences, stopped at {_f(g('solve.lbfgsb_fd.seconds'), 0)} s at "
         f"{_f(g('solve.lbfgsb_fd.cost_ratio'), 1)}x the cost", f">= {_f(g('solve.speedup_vs_lbfgsb_fd'), 1)}x"),
        ("solve, same, the stage's loss (Cauchy at the least-squares RMS, after it; a later process)",
         f"LM {_f(g('solve.lm_cauchy.seconds'), 1)} s",
         f"LM least squares in that process {_f(g('solve.lm_cauchy.lm_seconds'), 1)} s",
         f"{_f(g('solve.lm_cauchy.seconds_vs_lm'))}x the time"),
        ("solve, same, the stage's whole default (that loss, mirror pairs, holds for the skeleton, skin weights last; "
         "that process)",
         f"LM {_f(g('solve.lm_stage.seconds'), 1)} s, {_f(g('solve.lm_stage.rms_mm'))} mm",
         f"LM least squares in that process {_f(g('solve.lm_stage.lm_seconds'), 1)} s",
         f"{_f(g('solve.lm_stage.seconds_vs_lm'))}x the time"),
        ("k-NN pose-space weights, 100 examples x 10k queries",
         f"{_f(g('posespace_weights.knn_queries_per_second') / 1e6)} M queries/s", "per-query Python loop",
         f"{_f(g('posespace_weights.ratio_vs_naive_loop'), 1)}x"),
        ("displacement rays (Embree + float64 re-intersection), one core",
         f"{_f(g('displace.rays_per_second_per_core') / 1e6)} M rays/s",
         f"plain cast {_f(g('displace.plain_cast_rays_per_second') / 1e6)} M rays/s; Embree alone "
         f"{_f(g('displace.embree_only_rays_per_second') / 1e6)} M rays/s; naive numpy "
         f"{_f(g('displace.naive_rays_per_second'), 0)} rays/s",
         f"{_f(g('displace.ratio_vs_plain_cast'))}x plain; {_f(g('displace.share_of_embree_only'))} of Embree; "
         f"{g('displace.ratio_vs_naive'):.2g}x naive"),
        ("thin-plate fill, level 5, per scan", f"{_f(g('displace.fill_seconds_per_scan'), 3)} s",
         f"refactorised per scan {_f(g('displace.fill_seconds_per_scan_rebuilt'), 3)} s",
         f"{_f(g('displace.fill_ratio_vs_rebuilt'))}x"),
        ("PosableBody.evaluate, level 5, one core, single / batched (float64)",
         f"{_f(g('posespace.poses_per_second_single'), 0)} / {_f(g('posespace.poses_per_second'), 0)} poses/s",
         f"UsdSkel.BakeSkinning LBS, same points, {_f(g('posespace.usdskel_poses_per_second'), 0)}/s",
         f"{_f(g('posespace.ratio_single_vs_usdskel'))}x / {_f(g('posespace.ratio_vs_usdskel'))}x"),
        ("same, float32 single / batched", f"{_f(g('posespace.poses_per_second_float32_single'), 0)} / "
         f"{_f(g('posespace.poses_per_second_float32'), 0)} poses/s", "same",
         f"{_f(g('posespace.ratio_float32_single_vs_usdskel'))}x / {_f(g('posespace.ratio_float32_vs_usdskel'))}x"),
        ("bake, level 5, 2 workers, warm / cold", f"{_f(g('bake.frames_per_second_level5_2workers_warm'), 0)} / "
         f"{_f(g('bake.frames_per_second_level5_2workers'), 0)} frames/s",
         f"UsdSkel.BakeSkinning + export {_f(g('bake.usdskel_frames_per_second_level5'), 0)}/s",
         f"{_f(g('bake.ratio_vs_usdskel_level5_2workers_warm'))}x / {_f(g('bake.ratio_vs_usdskel_level5'))}x"),
        ("same, against UsdSkel baking normals too (the bake's output), 1 / 2 workers warm",
         f"{_f(g('bake.frames_per_second_level5_1worker_warm'), 0)} / "
         f"{_f(g('bake.frames_per_second_level5_2workers_warm'), 0)} frames/s",
         f"UsdSkel points + normals {_f(g('bake.usdskel_normals_frames_per_second_level5'), 0)}/s",
         f"{_f(g('bake.ratio_vs_usdskel_normals_level5_1worker_warm'))}x / "
         f"{_f(g('bake.ratio_vs_usdskel_normals_level5_2workers_warm'))}x"),
        ("bake, level 4, 2 workers, warm / cold", f"{_f(g('bake.frames_per_second_level4_2workers_warm'), 0)} / "
         f"{_f(g('bake.frames_per_second_level4_2workers'), 0)} frames/s",
         f"UsdSkel {_f(g('bake.usdskel_frames_per_second_level4'), 0)}/s",
         f"{_f(g('bake.ratio_vs_usdskel_level4_2workers_warm'))}x / {_f(g('bake.ratio_vs_usdskel_level4'))}x"),
        ("compose, quick asset", f"{g('compose.variants')} variants in {_f(g('compose.seconds'), 1)} s", "", ""),
        (f"peak memory, {g('memory.preset')} session ({g('memory.scans')} scans): build / level-5 bake",
         f"{_f(g('memory.build_peak_mib'), 0)} / {_f(g('memory.bake_peak_mib'), 0)} MiB",
         f"imports alone {_f(g('memory.floor_mib'), 0)} MiB; goal 4096",
         f"{_f(g('memory.ratio_vs_goal'))} of the goal"),
    ]
    lines = ["| benchmark | ours | baseline | ratio |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if len(argv) not in (2, 3):
        print(__doc__, file=sys.stderr)
        return 2
    quick, paper = (json.loads(Path(p).read_text()) for p in argv[:2])
    results = json.loads(Path(argv[2] if len(argv) == 3 else "benchmarks/results.json").read_text())
    print(figures_table(quick, paper))
    print()
    print(speeds_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
