"""Comparing asset folders file by file: what the reliability and determinism tests share.

Two runs of a stage on the same inputs must write the same bytes, apart from the named fields of ``posable.json``
that measure the run itself (:data:`RUN_FIELDS`: the stages' wall-clock timings; no layer or texture holds any).
Everything else is compared byte for byte; the lock file (a holder's pid while a run holds it) is the only file
left out.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

RUN_FIELDS: dict[str, tuple[str, ...]] = {"posable.json": ("timings",)}
"""Per JSON file (relative to the asset), the top-level keys that may differ between identical runs: the stages'
wall-clock timings (:func:`pipeline.asset.record_timings`). Layers and textures have none: they are compared whole."""
LOCK = ".posable.lock"
TEMP_MARK = ".tmp-"
STAGE_OUTPUTS: tuple[tuple[str, str], ...] = (
    ("ingest", r"scans/[^/]+\.usdc"),
    ("markers", r"scans/[^/]+\.markers\.usda"),
    ("solve", r"rig/.+"),
    ("template", r"template/.+"),
    ("displace", r"displacement/.+|examples\.usda"),
    ("compose", r"poses/.+|payload\.usdc|asset\.usda"),
)
"""Which stage writes which files of an asset (docs/file-formats.md), in stage order."""
STAGES = tuple(stage for stage, _ in STAGE_OUTPUTS)


def normalised(rel: str, data: bytes) -> bytes:
    """``data`` without the run's own fields of ``rel`` (:data:`RUN_FIELDS`), written as the pipeline writes JSON."""
    if rel not in RUN_FIELDS:
        return data
    record = json.loads(data)
    for name in RUN_FIELDS[rel]:
        record.pop(name, None)
    return (json.dumps(record, indent=2, sort_keys=True) + "\n").encode()


def stage_of(rel: str) -> str | None:
    """The stage that writes ``rel`` (a path relative to the asset), or None (posable.json, the lock, anim/...,
    temporary files)."""
    if TEMP_MARK in rel:
        return None
    for stage, pattern in STAGE_OUTPUTS:
        if re.fullmatch(pattern, rel):
            return stage
    return None


def asset_files(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` but the lock, as ``{relative path: normalised bytes}``."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if path.is_file() and rel != LOCK:
            out[rel] = normalised(rel, path.read_bytes())
    return out


def temporaries(root: Path) -> list[str]:
    """Temporary files and folders under ``root`` (what a killed writer leaves: ``.<name>.tmp-*``)."""
    return sorted(p.relative_to(root).as_posix() for p in root.rglob(f"*{TEMP_MARK}*"))


def differences(got: dict[str, bytes], want: dict[str, bytes]) -> list[str]:
    """The relative paths that are missing, extra or different between two :func:`asset_files` results."""
    return sorted(rel for rel in set(got) | set(want) if got.get(rel) != want.get(rel))
