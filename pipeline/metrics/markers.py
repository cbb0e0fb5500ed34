"""The markers section: marker finding and labelling against the true marker positions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pipeline.asset import AssetLayout
from pipeline.errors import InputError
from pipeline.metrics.truth import scan_truth, truth_index
from pipeline.session import Session

NAME = "markers"

MATCH_RADII = 2.0
"""A found dot is the true marker within this many dot radii of it (the identity used for
recall, precision and label accuracy); the position error is measured separately."""


def needs(layout: AssetLayout, session: Session) -> Path:
    return layout.markers_layer(session.reference_scan)


def section(layout: AssetLayout, session: Session, truth_dir: Path) -> dict[str, Any]:
    """Marker finding and labelling against the true marker positions of every scan.

    ``recall``: share of the markers visible in a scan (truth) that a found dot matches;
    ``precision``: share of found dots that match a painted marker; ``position_error_mm``:
    distance from a matched dot to its true marker (mean, p95); ``label_accuracy``: share of
    dots with status ``labelled`` whose label is their true marker; ``doubtful``: dots with
    status ``doubtful``; ``labelled``, ``unlabelled``, ``wrong_labels``: counts; ``per_scan``.
    """
    from pipeline.usd.markers import marker_positions, read_markers

    index = truth_index(truth_dir)
    labels = index["marker_labels"]
    radius = session.markerset.dot_radius
    visible_total = found_visible = found_total = matched_total = 0
    errors: list[float] = []
    labelled = right = doubtful = unlabelled = 0
    per_scan = {}
    for scan in session.scans:
        path = layout.markers_layer(scan.name)
        if not path.is_file():
            raise InputError(path, "missing: run the markers stage first")
        records = read_markers(path)
        truth = scan_truth(truth_dir, scan.name)
        painted = np.flatnonzero(truth["marker_painted"])
        true_pos = truth["markers"][painted]
        found = marker_positions(records)
        if len(found):
            distance, nearest = cKDTree(true_pos).query(found)
        else:
            distance, nearest = np.zeros(0), np.zeros(0, int)
        match = np.where(distance <= MATCH_RADII * radius, painted[nearest] if len(found) else -1, -1)
        visible = set(np.flatnonzero(truth["marker_visible"]).tolist())
        hits = set(match[match >= 0].tolist())
        visible_total += len(visible)
        found_visible += len(visible & hits)
        found_total += len(found)
        matched_total += int((match >= 0).sum())
        errors.extend(distance[match >= 0].tolist())
        scan_wrong = 0
        for rec, m in zip(records, match, strict=True):
            if rec.status == "labelled":
                labelled += 1
                ok = m >= 0 and labels[m] == rec.label
                right += ok
                scan_wrong += not ok
            elif rec.status == "doubtful":
                doubtful += 1
            else:
                unlabelled += 1
        per_scan[scan.name] = {"found": len(found), "visible": len(visible), "recall": len(visible & hits) /
                               max(len(visible), 1), "wrong_labels": scan_wrong}
    err_mm = np.array(errors) * 1000.0
    return {
        "recall": found_visible / max(visible_total, 1),
        "precision": matched_total / max(found_total, 1),
        "position_error_mm": {"mean": float(err_mm.mean()) if len(err_mm) else None,
                              "p95": float(np.percentile(err_mm, 95)) if len(err_mm) else None},
        "label_accuracy": right / max(labelled, 1),
        "doubtful": doubtful,
        "labelled": labelled,
        "unlabelled": unlabelled,
        "wrong_labels": labelled - right,
        "per_scan": per_scan,
    }


def rows(m: dict[str, Any]) -> list[tuple[str, str]]:
    return [("markers recall", f"{m['recall']:.4f}"), ("markers precision", f"{m['precision']:.4f}"),
            ("marker position error mean / p95 (mm)",
             f"{m['position_error_mm']['mean']:.2f} / {m['position_error_mm']['p95']:.2f}"),
            ("label accuracy", f"{m['label_accuracy']:.4f}"),
            ("labelled / doubtful / unlabelled dots", f"{m['labelled']} / {m['doubtful']} / {m['unlabelled']}")]
