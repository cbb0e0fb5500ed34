"""Comparing asset folders file by file: what the reliability and determinism tests share.

Two runs of a stage on the same inputs must write the same bytes, apart from named provenance fields that measure
the run itself (:data:`PROVENANCE_FIELDS`). Everything else is compared byte for byte; the lock file (a holder's
pid while a run holds it) is the only file left out.
"""

from __future__ import annotations

import re
from pathlib import Path

PROVENANCE_FIELDS: dict[str, tuple[str, ...]] = {"rig/skeleton.usda": ("seconds",)}
"""Per file (relative to the asset), the ``double`` fields that may differ between identical runs: the solve
report's wall time. Each must occur exactly once in its file, so a skip never hides more than it names."""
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


def _field(name: str) -> re.Pattern[bytes]:
    return re.compile(rb"(double " + re.escape(name).encode() + rb" = )[^\s]+")


def normalised(rel: str, data: bytes) -> bytes:
    """``data`` with the provenance fields of ``rel`` (:data:`PROVENANCE_FIELDS`) replaced by a placeholder."""
    for name in PROVENANCE_FIELDS.get(rel, ()):
        data, count = _field(name).subn(rb"\1<run-dependent>", data)
        assert count == 1, f"{rel}: expected one '{name}' field to skip, found {count}"
    return data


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
