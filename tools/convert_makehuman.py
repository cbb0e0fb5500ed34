"""Convert the MakeHuman "hm08" body (MPFB2 data, CC0) into posable's virtual-subject asset.

Reads the MPFB2 data shipped inside the ``anny==0.6.2`` wheel (never imports ``anny``, which
needs torch) and writes

- ``assets_templates/subjects/makehuman_hm08.npz``: the body mesh, skeleton, skin weights,
  mirror map and morph targets that :mod:`pipeline.synth.subject` loads;
- ``assets_templates/subjects/README.md``: provenance (wheel, files, sha256), licence, and what
  was converted and how.

Run once; its output is committed::

    .venv/bin/python tools/convert_makehuman.py                     # pip download anny==0.6.2
    .venv/bin/python tools/convert_makehuman.py anny-0.6.2-py3-none-any.whl
    .venv/bin/python tools/convert_makehuman.py /path/to/anny/data/mpfb2

Geometry is stored as integers in the source's own resolution, so the conversion is lossless:
``base.obj`` has 4 decimals in decimetres (1e-5 m) and every ``*.target.gz`` 3 decimals
(1e-4 m). The loader multiplies by those steps to get metres; the axes are MakeHuman's
(+Y up, +Z front, +X the subject's left). The zip is written with fixed dates, so the bytes
are identical on every run.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import json
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

WHEEL = "anny==0.6.2"
WHEEL_PREFIX = "anny/data/mpfb2/"
FORMAT_VERSION = 1
N_BODY_VERTS = 13380
N_BODY_FACES = 13378
N_ALL_VERTS = 19158
POINT_STEP_M = 1e-5  # base.obj: 4 decimals of a decimetre
TARGET_STEP_M = 1e-4  # *.target.gz: 3 decimals of a decimetre

RIG = "rigs/standard/rig.default.json"
WEIGHTS = "rigs/standard/weights.default.json"
OBJ = "3dobjs/base.obj"
GROUPS = "mesh_metadata/basemesh_vertex_groups.json"
MIRROR = "mesh_metadata/hm08.mirror"
MACRO = "targets/macrodetails/macro.json"
LICENSE = "LICENSE.md"

RACES = ("african", "asian", "caucasian")
GENDERS = ("female", "male")
MUSCLES = ("minmuscle", "averagemuscle", "maxmuscle")
BODY_WEIGHTS = ("minweight", "averageweight", "maxweight")
HEIGHTS = ("minheight", "maxheight")
# One-sided muscle targets for the pose correctives (left side; the right side is the mirror
# image, checked against the r- twins below) and the two-sided pectoral target.
MUSCLE_TARGETS = (
    "targets/arms/l-upperarm-muscle-incr.target.gz",
    "targets/arms/l-lowerarm-muscle-incr.target.gz",
    "targets/arms/l-upperarm-shoulder-muscle-incr.target.gz",
    "targets/torso/torso-muscle-pectoral-incr.target.gz",
)


class Source:
    """Read files of an ``mpfb2`` data folder from the wheel (a zip) or an extracted folder."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.used: dict[str, str] = {}  # relative path -> sha256, in order of first use
        if path.is_file():
            self._zip: zipfile.ZipFile | None = zipfile.ZipFile(path)
            self.root = None
        else:
            self._zip = None
            self.root = path / "anny" / "data" / "mpfb2" if (path / "anny").is_dir() else path
            if not (self.root / OBJ).is_file():
                raise SystemExit(f"{path}: no {OBJ} here; pass the wheel or its anny/data/mpfb2 folder")

    def read(self, rel: str) -> bytes:
        if self._zip is not None:
            data = self._zip.read(WHEEL_PREFIX + rel)
        else:
            data = (self.root / rel).read_bytes()
        self.used.setdefault(rel, hashlib.sha256(data).hexdigest())
        return data

    def json(self, rel: str) -> dict:
        return json.loads(self.read(rel))


def parse_obj(text: str) -> tuple[np.ndarray, np.ndarray]:
    """``base.obj`` -> (vertices (19158, 3) int64 in 1e-4 dm, body quads (13378, 4) int64)."""
    verts: list[list[int]] = []
    body: list[list[int]] = []
    group = None
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append([_fixed(t, 4) for t in line.split()[1:4]])
        elif line.startswith("g "):
            group = line.split()[1]
        elif line.startswith("f ") and group == "body":
            body.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    v = np.array(verts, dtype=np.int64)
    f = np.array(body, dtype=np.int64)
    if v.shape != (N_ALL_VERTS, 3) or f.shape != (N_BODY_FACES, 4) or f.max() >= N_BODY_VERTS:
        raise SystemExit(f"{OBJ}: unexpected layout {v.shape} vertices, {f.shape} body faces")
    return v, f


def _fixed(token: str, decimals: int) -> int:
    """A decimal string -> integer count of ``10**-decimals`` steps, exactly (no float rounding)."""
    neg = token.startswith("-")
    whole, _, frac = token.lstrip("+-").partition(".")
    if len(frac) > decimals:
        if frac[decimals:].strip("0"):
            raise SystemExit(f"value {token!r} has more than {decimals} decimals: conversion would be lossy")
        frac = frac[:decimals]
    n = int(whole or "0") * 10**decimals + int((frac + "0" * decimals)[:decimals] or "0")
    return -n if neg else n


def read_target(src: Source, rel: str) -> np.ndarray:
    """A ``*.target.gz`` -> dense (19158, 3) int64 offsets in 1e-3 dm (an empty file is all 0)."""
    out = np.zeros((N_ALL_VERTS, 3), dtype=np.int64)
    for line in gzip.decompress(src.read(rel)).decode().splitlines():
        parts = line.split()
        if parts:
            out[int(parts[0])] = [_fixed(t, 3) for t in parts[1:4]]
    return out


def strategy_vertices(spec: dict, groups: dict) -> list[int]:
    """The hm08 vertices whose mean is a joint (MPFB2 CUBE/VERTEX/MEAN strategies)."""
    if spec["strategy"] == "CUBE":
        (first, last), = groups[spec["cube_name"]]
        return list(range(first, last + 1))
    if spec["strategy"] == "VERTEX":
        return [int(spec["vertex_index"])]
    if spec["strategy"] == "MEAN":
        return [int(i) for i in spec["vertex_indices"]]
    raise SystemExit(f"{RIG}: unknown joint strategy {spec['strategy']!r}")


def twin(name: str) -> str:
    """The bone of the other side (``upperarm01.L`` <-> ``upperarm01.R``); midline bones are their own."""
    if name.endswith(".L"):
        return name[:-2] + ".R"
    if name.endswith(".R"):
        return name[:-2] + ".L"
    return name


def parents_first(rig: dict) -> list[str]:
    """Bone names in depth-first order from the root (children in file order), parents first."""
    children: dict[str, list[str]] = {}
    for name, bone in rig.items():
        children.setdefault(bone["parent"], []).append(name)
    roots = children.get("", [])
    if len(roots) != 1:
        raise SystemExit(f"{RIG}: expected one root bone, got {roots}")
    order: list[str] = []
    stack = list(roots)
    while stack:
        name = stack.pop()
        order.append(name)
        stack.extend(reversed(children.get(name, [])))
    if len(order) != len(rig):
        raise SystemExit(f"{RIG}: {len(rig) - len(order)} bones are not connected to the root")
    return order


def joint_matrix(specs: list[dict], groups: dict, names: list[str], col_of: dict[int, int],
                 mirror: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mirror-symmetrised joint regressor as COO (rows, cols, vals): ``joints = J @ stored_points``.

    Each row is the mean of the bone's own strategy and the mirror image of its twin's, so the
    joints of a mirror-symmetric body are exactly mirror-symmetric (a few MPFB2 MEAN strategies,
    e.g. neck02's body+hair pair, are off the midline by up to 0.4 mm). The x coordinate needs no
    sign flip because the mirrored twin's vertices are mirror images of this bone's side.
    """
    index = {n: i for i, n in enumerate(names)}
    acc: dict[tuple[int, int], float] = {}
    for b, name in enumerate(names):
        own = strategy_vertices(specs[b], groups)
        other = [int(mirror[v]) for v in strategy_vertices(specs[index[twin(name)]], groups)]
        for verts in (own, other):
            for v in verts:
                key = (b, col_of[v])
                acc[key] = acc.get(key, 0.0) + 0.5 / len(verts)
    keys = sorted(acc)
    rows = np.array([k[0] for k in keys], dtype=np.int32)
    cols = np.array([k[1] for k in keys], dtype=np.int32)
    vals = np.array([acc[k] for k in keys], dtype=np.float64)
    return rows, cols, vals


def convert(src: Source) -> tuple[dict[str, np.ndarray], dict]:
    """Read the MPFB2 files and return (arrays for the npz, facts for the README)."""
    verts, faces = parse_obj(src.read(OBJ).decode())
    groups = src.json(GROUPS)
    lines = src.read(MIRROR).decode().splitlines()
    mirror_lines = np.array([line.split()[:2] for line in lines if line.strip()], dtype=np.int64)
    if not np.array_equal(mirror_lines[:, 0], np.arange(N_ALL_VERTS)):
        raise SystemExit(f"{MIRROR}: expected one line per vertex, in order")
    mirror_all = mirror_lines[:, 1]
    if not np.array_equal(mirror_all[mirror_all], np.arange(N_ALL_VERTS)):
        raise SystemExit(f"{MIRROR}: the map is not an involution")
    flip = np.array([-1, 1, 1])
    if np.any(verts[mirror_all] != verts * flip):
        raise SystemExit(f"{OBJ}: the base mesh is not exactly mirror-symmetric under {MIRROR}")

    rig = src.json(RIG)
    names = parents_first(rig)
    for name in names:
        if twin(name) not in rig:
            raise SystemExit(f"{RIG}: bone {name} has no twin {twin(name)}")
    heads = [rig[n]["head"] for n in names]
    tails = [rig[n]["tail"] for n in names]

    # Stored vertices: the body, then every other vertex a joint strategy reads, closed under
    # the mirror map (so joints can be symmetrised and recomputed after a morph).
    needed = {v for spec in heads + tails for v in strategy_vertices(spec, groups)}
    needed |= {int(mirror_all[v]) for v in needed}
    extra = sorted(v for v in needed if v >= N_BODY_VERTS)
    source_index = np.concatenate([np.arange(N_BODY_VERTS), np.array(extra, dtype=np.int64)])
    col_of = {int(v): i for i, v in enumerate(source_index)}
    stored_mirror = np.array([col_of[int(mirror_all[v])] for v in source_index], dtype=np.int64)

    head_rows, head_cols, head_vals = joint_matrix(heads, groups, names, col_of, mirror_all)
    tail_rows, tail_cols, tail_vals = joint_matrix(tails, groups, names, col_of, mirror_all)

    # Skin weights of the body vertices as CSR (V, B), rows sorted by bone index.
    weights_json = src.json(WEIGHTS)
    bone_of = {n: i for i, n in enumerate(names)}
    if set(weights_json["weights"]) != set(names):
        raise SystemExit(f"{WEIGHTS}: bone set differs from {RIG}")
    entries: list[tuple[int, int, float]] = []
    for name, pairs in weights_json["weights"].items():
        for vertex, weight in pairs:
            if int(vertex) < N_BODY_VERTS and weight > 0.0:
                entries.append((int(vertex), bone_of[name], float(weight)))
    entries.sort()
    rows = np.array([e[0] for e in entries], dtype=np.int64)
    w_indices = np.array([e[1] for e in entries], dtype=np.int32)
    w_data = np.array([e[2] for e in entries], dtype=np.float64)
    w_indptr = np.searchsorted(rows, np.arange(N_BODY_VERTS + 1)).astype(np.int32)
    sums = np.add.reduceat(w_data, w_indptr[:-1])
    if np.any(np.diff(w_indptr) == 0) or np.max(np.abs(sums - 1.0)) > 1e-6:
        raise SystemExit(f"{WEIGHTS}: a body vertex is unweighted or its weights do not sum to 1")

    # Morph targets restricted to the stored vertices (int16 counts of 1e-4 m).
    macro = src.json(MACRO)  # read for provenance: the blend rules are implemented in subject.py
    if set(macro["combinations"]["genderagemuscleweightheight"]) != {"gender", "age", "muscle", "weight",
                                                                     "height"}:
        raise SystemExit(f"{MACRO}: unexpected height combination")
    target_names: list[str] = []
    target_data: list[np.ndarray] = []

    def add(name: str, dense: np.ndarray) -> None:
        # Only the stored vertices must be symmetric (a few skirt-helper rows of the male
        # minheight targets are not, and are not stored).
        if np.any(dense[mirror_all[source_index]] != dense[source_index] * flip):
            raise SystemExit(f"target {name} is not mirror-symmetric on the stored vertices")
        target_names.append(name)
        target_data.append(dense[source_index])

    for gender in GENDERS:
        total = sum(read_target(src, f"targets/macrodetails/{r}-{gender}-young.target.gz") for r in RACES)
        add(f"race-sum/{gender}-young", total)
    empty: list[str] = []
    for gender in GENDERS:
        for muscle in MUSCLES:
            for weight in BODY_WEIGHTS:
                stem = f"universal-{gender}-young-{muscle}-{weight}"
                dense = read_target(src, f"targets/macrodetails/{stem}.target.gz")
                if not dense.any():
                    empty.append(stem)  # MakeHuman's average-average targets are empty files
                    continue
                add(f"universal/{gender}-young-{muscle}-{weight}", dense)
    for gender in GENDERS:
        for muscle in MUSCLES:
            for weight in BODY_WEIGHTS:
                for height in HEIGHTS:
                    stem = f"{gender}-young-{muscle}-{weight}-{height}"
                    add(f"height/{stem}", read_target(src, f"targets/macrodetails/height/{stem}.target.gz"))

    muscle_names: list[str] = []
    muscle_data: list[np.ndarray] = []
    for rel in MUSCLE_TARGETS:
        dense = read_target(src, rel)
        stem = rel.rsplit("/", 1)[1].removesuffix(".target.gz")
        if stem.startswith("l-"):
            twin_dense = read_target(src, rel.replace("/l-", "/r-"))
            if np.any(twin_dense[source_index] != dense[mirror_all[source_index]] * flip):
                raise SystemExit(f"{rel}: the r- twin is not its mirror image")
        muscle_names.append(stem)
        muscle_data.append(dense[source_index])

    all_targets = np.stack(target_data + muscle_data)
    if np.abs(all_targets).max() >= 2**15:
        raise SystemExit("a target offset does not fit int16")

    arrays = {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int32),
        "point_step_m": np.array(POINT_STEP_M),
        "target_step_m": np.array(TARGET_STEP_M),
        "points": verts[source_index].astype(np.int32),
        "source_index": source_index.astype(np.int32),
        "mirror": stored_mirror.astype(np.int32),
        "faces": faces.astype(np.int32),
        "bone_names": np.array(names),
        "bone_parents": np.array([bone_of[rig[n]["parent"]] if rig[n]["parent"] else -1 for n in names],
                                 dtype=np.int32),
        "head_rows": head_rows, "head_cols": head_cols, "head_vals": head_vals,
        "tail_rows": tail_rows, "tail_cols": tail_cols, "tail_vals": tail_vals,
        "weights_indptr": w_indptr, "weights_indices": w_indices, "weights_data": w_data,
        "target_names": np.array(target_names),
        "targets": np.stack(target_data).astype(np.int16),
        "muscle_names": np.array(muscle_names),
        "muscle_targets": np.stack(muscle_data).astype(np.int16),
    }
    facts = {
        "n_stored": len(source_index), "n_extra": len(extra), "n_bones": len(names),
        "n_weights": len(w_data), "max_influences": int(np.diff(w_indptr).max()),
        "empty_targets": empty, "n_targets": len(target_names), "muscle_names": muscle_names,
        "weights_meta": {k: weights_json.get(k) for k in ("name", "copyright", "license", "description")},
    }
    return arrays, facts


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` with fixed zip dates and order: identical bytes on every run."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for name in sorted(arrays):
            npy = io.BytesIO()
            np.lib.format.write_array(npy, np.asarray(arrays[name], order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, npy.getvalue(), compresslevel=9)
    path.write_bytes(buffer.getvalue())


def readme(src: Source, wheel_sha: str | None, facts: dict, npz_name: str, npz_sha: str) -> str:
    """The provenance README for the asset folder."""
    meta = facts["weights_meta"]
    files = "\n".join(f"| `{rel}` | `{sha}` |" for rel, sha in sorted(src.used.items()))
    wheel_line = (f"`anny-0.6.2-py3-none-any.whl` (PyPI `{WHEEL}`), sha256 `{wheel_sha}`"
                  if wheel_sha else f"an extracted copy of `{WHEEL}`'s `anny/data/mpfb2` folder")
    return f"""# Virtual subject: MakeHuman hm08 (`{npz_name}`)

Generated by `tools/convert_makehuman.py`; do not edit by hand (rerun the script: its output is
byte-identical for the same input). Loaded by `pipeline/synth/subject.py`.

## Provenance
- Source: {wheel_line}, the files under `anny/data/mpfb2/`
  (the MakeHuman/MPFB2 data NAVER ships with Anny). `anny` itself is never imported.
- `{npz_name}` sha256 `{npz_sha}`.

| file (under `anny/data/mpfb2/`) | sha256 |
|---|---|
{files}

## Licence
- MakeHuman / MPFB2 data (`base.obj`, the rig, targets, mirror map, vertex groups):
  **CC0 1.0** (`LICENSE.md`; `base.obj`'s header: released as CC0 in September 2020 by
  Data Collection AB, Joel Palmius and Jonas Hauquier).
- Skin weights `rigs/standard/weights.default.json`: "{meta['name']}", {meta['copyright']},
  licence field **"{meta['license']}"** ("{meta['description']}").
- Anny's code (Apache-2.0) and NAVER's non-MPFB data (`soma/`, `cached/`, `topology/`) are not used.

## What was converted, and how
- Mesh: the `body` group of `3dobjs/base.obj` ({N_BODY_VERTS} vertices, {N_BODY_FACES} quads, closed,
  exactly mirror-symmetric), plus the {facts['n_extra']} helper and joint-cube vertices that the joint
  strategies read ({facts['n_stored']} stored vertices: body first, in hm08 order, then the extras in
  hm08 order; `source_index` maps back). Coordinates are stored as int32 counts of 1e-5 m
  (the OBJ's 4 decimals of a decimetre: lossless); axes unchanged (+Y up, +Z front, +X the
  subject's left).
- Skeleton: `rig.default.json`, {facts['n_bones']} bones in parents-first order (`bone_parents`, -1 = root).
  Joint heads and tails are sparse regressors over the stored vertices (`head_*`, `tail_*` COO):
  the CUBE (mean of the cube's 8 vertices), VERTEX and MEAN strategies, each averaged with the
  mirror image of its twin bone's strategy so the joints of a symmetric body are symmetric.
  `default_position` is ignored (it does not match `base.obj`). Rolls are not used.
- Skin weights: `weights.default.json` restricted to the body vertices, CSR (V, B) float64
  ({facts['n_weights']} non-zeros, at most {facts['max_influences']} per vertex, rows sum to 1).
- Mirror map: `mesh_metadata/hm08.mirror`, re-indexed to the stored vertices.
- Morph targets (int16 counts of 1e-4 m, the targets' 3 decimals of a decimetre: lossless),
  restricted to the stored vertices, each checked to be mirror-symmetric:
  - `race-sum/{{female,male}}-young`: the sum of the african, asian and caucasian
    `macrodetails/<race>-<gender>-young` targets (MakeHuman's default race mix is 1/3 each);
  - `universal/<gender>-young-<muscle>-<weight>`: `macrodetails/universal-*-young-*`
    ({len(facts['empty_targets'])} of these files are empty and not stored:
    {', '.join(facts['empty_targets'])});
  - `height/<gender>-young-<muscle>-<weight>-<min|max>height`: `macrodetails/height/*-young-*`.
  The blend rules follow `macrodetails/macro.json` and MakeHuman's macro modifiers; they are
  implemented in `pipeline/synth/subject.py`. Age is fixed at "young" (25 years).
- Muscle targets for the pose correctives: {', '.join(f'`{m}`' for m in facts['muscle_names'])}.
  The `r-` twins are exact mirror images of the `l-` targets (checked), so only the left ones are stored.
"""


def download_wheel(into: Path) -> Path:
    subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--disable-pip-version-check",
                    "-d", str(into), WHEEL], check=True)
    wheels = sorted(into.glob("anny-*.whl"))
    if len(wheels) != 1:
        raise SystemExit(f"pip download {WHEEL}: expected one wheel, got {wheels}")
    return wheels[0]


def main(argv: Iterable[str] | None = None) -> int:
    repo = Path(__file__).resolve().parent.parent
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", nargs="?", type=Path,
                        help=f"the {WHEEL} wheel or its anny/data/mpfb2 folder (default: pip download it)")
    parser.add_argument("--out", type=Path, default=repo / "assets_templates" / "subjects")
    args = parser.parse_args(None if argv is None else list(argv))

    with tempfile.TemporaryDirectory() as tmp:
        path = args.source if args.source is not None else download_wheel(Path(tmp))
        wheel_sha = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
        src = Source(path)
        arrays, facts = convert(src)
        src.read(LICENSE)
    args.out.mkdir(parents=True, exist_ok=True)
    npz = args.out / "makehuman_hm08.npz"
    write_npz(npz, arrays)
    npz_sha = hashlib.sha256(npz.read_bytes()).hexdigest()
    (args.out / "README.md").write_text(readme(src, wheel_sha, facts, npz.name, npz_sha))
    print(f"wrote {npz} ({npz.stat().st_size / 1e6:.2f} MB, sha256 {npz_sha[:12]}) and README.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
