"""Motion files: BVH, TRC and C3D read what they write, and every bad file is an InputError naming it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from motion_samples import SMALL_BVH

from pipeline.errors import InputError
from pipeline.formats.bvh import (
    Bvh,
    BvhJoint,
    axis_matrix,
    euler_angles,
    euler_matrix,
    format_bvh,
    parse_bvh,
    read_bvh,
    write_bvh,
)
from pipeline.formats.c3d import read_c3d, write_c3d
from pipeline.formats.trc import format_trc, parse_trc, read_trc, trajectories, write_trc
from pipeline.synth.motion import mocap_hierarchy

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _take(frames: int = 5, seed: int = 0) -> Bvh:
    joints = mocap_hierarchy()
    rng = np.random.default_rng(seed)
    motion = rng.uniform(-170.0, 170.0, (frames, sum(len(j.channels) for j in joints)))
    return Bvh(joints, 1.0 / 30.0, motion, "take.bvh")


def _same(a: Bvh, b: Bvh) -> None:
    assert a.joints == b.joints
    assert a.frame_time == b.frame_time
    np.testing.assert_array_equal(a.motion, b.motion)




# ----------------------------------------------------------------------------------------------
# BVH

def test_bvh_round_trip_is_exact(tmp_path):
    take = _take()
    write_bvh(tmp_path / "take.bvh", take)
    back = read_bvh(tmp_path / "take.bvh")
    _same(take, back)
    assert back.names[:3] == ("Hips", "Spine", "Spine1") and back.joints[4].end_site == (0.0, 18.0, 0.0)
    assert back.joints[1].rotation_order == "ZXY" and back.frame_rate == pytest.approx(30.0)
    again = parse_bvh(format_bvh(back), "again.bvh")  # and the text is stable
    assert format_bvh(again) == format_bvh(take)


def test_bvh_fixed_decimals_round_trip_to_the_decimals():
    take = _take()
    back = parse_bvh(format_bvh(take, precision=6))
    assert back.joints == take.joints
    np.testing.assert_allclose(back.motion, take.motion, rtol=0, atol=5.1e-7)


def test_bvh_semantics_offsets_positions_and_channel_order():
    bvh = parse_bvh(SMALL_BVH, "small.bvh")
    assert bvh.names == ("Hips", "Spine") and bvh.frame_count == 2 and bvh.frame_time == 0.04
    assert bvh.joints[0].channels[:3] == ("Xposition", "Yposition", "Zposition")
    world = bvh.world_frames()
    np.testing.assert_allclose(world[0, 1, :3, 3], [0, 110, 0])  # rest: offsets add up
    # Frame 2: root at (1, 100, 2) turned by Xrotation 90 (Rz(0) Rx(90) Ry(0)), so the spine's
    # offset (0, 10, 0) points along +Z; the spine's Yrotation 90 turns its own frame only.
    np.testing.assert_allclose(world[1, 1, :3, 3], [1, 100, 12], atol=1e-12)
    np.testing.assert_allclose(world[1, 1, :3, :3], euler_matrix("ZXY", [0, 90, 0]) @ euler_matrix("ZXY", [0, 0, 90]),
                               atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_angles_invert_euler_matrix_even_at_gimbal_lock(order):
    rng = np.random.default_rng(1)
    angles = rng.uniform(-179.0, 179.0, (400, 3))
    angles[:, 1] = rng.uniform(-89.0, 89.0, 400)
    angles[:5, 1], angles[5:10, 1] = 90.0, -90.0
    matrices = euler_matrix(order, angles)
    back = euler_angles(order, matrices)
    np.testing.assert_allclose(euler_matrix(order, back), matrices, atol=1e-12)
    np.testing.assert_allclose(back[10:], angles[10:], atol=1e-9)
    # R = R_first R_second R_third, each about a coordinate axis.
    for k in range(3):
        only = np.zeros(3)
        only[k] = 30.0
        np.testing.assert_allclose(euler_matrix(order, only), axis_matrix("XYZ".index(order[k]), np.radians(30.0)),
                                   atol=1e-15)


@pytest.mark.parametrize(("edit", "line", "message"), [
    (lambda t: t.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation"), 9,
     "declares 3 channels"),
    (lambda t: t.replace("CHANNELS 6", "CHANNELS 7"), 5, "declares 7 channels"),
    (lambda t: t.replace("1 100 2 0 90 0 0 0 90\n", ""), 19, "truncated"),
    (lambda t: t.replace("1 100 2 0 90 0 0 0 90", "1 100 2 0 90 0 0 0"), 20, "has 8 values"),
    (lambda t: t.replace("1 100 2 0 90", "1 100 two 0 90"), 20, "'two' is not a number"),
    (lambda t: t.replace("1 100 2 0 90", "1 100 nan 0 90"), 20, "not a finite number"),
    (lambda t: t + "0 0 0 0 0 0 0 0 0\n", 21, "more frame lines"),
    (lambda t: t.replace("OFFSET 0 10 0", "OFFSET 0 10"), 8, "OFFSET needs 3 numbers"),
    (lambda t: t.replace("Zrotation Xrotation Yrotation\n    End", "Zrotation Xrotation Wrotation\n    End"), 9,
     "unknown channel"),
    (lambda t: t.replace("JOINT Spine", "JOINT Hips"), 6, "declared twice"),
    (lambda t: t.replace("Frames: 2", "Frames: two"), 17, "not an integer"),
    (lambda t: t.replace("Frame Time: 0.04", "Frame Time: 0"), 18, "must be positive"),
    (lambda t: t.replace("  }\n}\nMOTION", "  }\nMOTION"), 15, "before 'Hips'"),
    (lambda t: t.split("MOTION")[0], 15, "truncated file: no MOTION"),
    (lambda t: t.replace("HIERARCHY", "HIERARCHIE"), 1, "expected 'HIERARCHY'"),
])
def test_bvh_errors_name_the_file_and_line(tmp_path, edit, line, message):
    path = tmp_path / "bad.bvh"
    path.write_text(edit(SMALL_BVH))
    with pytest.raises(InputError) as err:
        read_bvh(path)
    assert err.value.where == f"{path}:{line}", str(err.value)
    assert message in err.value.what, str(err.value)


def test_bvh_missing_file_and_binary_garbage(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_bvh(tmp_path / "none.bvh")
    (tmp_path / "bin.bvh").write_bytes(b"HIERARCHY\n\xff\xfe\x00")
    with pytest.raises(InputError, match=r"bin\.bvh:2: not UTF-8"):
        read_bvh(tmp_path / "bin.bvh")


@FUZZ
@given(st.binary(max_size=600))
def test_bvh_random_bytes_only_ever_raise_input_errors(tmp_path_factory, data):
    path = tmp_path_factory.getbasetemp() / "fuzz.bvh"
    path.write_bytes(data)
    try:
        read_bvh(path)
    except InputError:
        pass


@FUZZ
@given(st.data())
def test_bvh_damaged_lines_only_ever_raise_input_errors(data):
    lines = SMALL_BVH.splitlines()
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(lines) - 1))
        action = data.draw(st.sampled_from(("delete", "duplicate", "replace", "token")))
        if action == "delete" and len(lines) > 1:
            del lines[i]
        elif action == "duplicate":
            lines.insert(i, lines[i])
        elif action == "replace":
            lines[i] = data.draw(st.text(max_size=30))
        else:
            tokens = lines[i].split() or [""]
            k = data.draw(st.integers(0, len(tokens) - 1))
            tokens[k] = data.draw(st.sampled_from(("{", "}", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "MOTION",
                                                   "-1", "1e400", "nan", "x", "99999999999", "")))
            lines[i] = " ".join(tokens)
    try:
        bvh = parse_bvh("\n".join(lines), "fuzz.bvh")
    except InputError as err:
        assert err.where.startswith("fuzz.bvh")
    else:  # whatever parses must also write and read back
        _same(bvh, parse_bvh(format_bvh(bvh), "fuzz.bvh"))


def test_bvh_writer_needs_parents_first():
    joints = (BvhJoint("a", -1, (0, 0, 0), ()), BvhJoint("b", 2, (0, 0, 0), ()), BvhJoint("c", 0, (0, 0, 0), ()))
    with pytest.raises(ValueError, match="parents first"):
        format_bvh(Bvh(joints, 0.1, np.zeros((1, 0))))


# ----------------------------------------------------------------------------------------------
# TRC

def _markers(frames: int = 6, markers: int = 4, seed: int = 2):
    rng = np.random.default_rng(seed)
    positions = rng.normal(0.0, 0.5, (frames, markers, 3)) + np.array([0.0, 1.2, 0.0])
    positions[1, -1] = np.nan
    positions[3:5, 0] = np.nan
    return trajectories([f"M{m:02d}" for m in range(markers)], positions, 120.0, first_frame=7)


@pytest.mark.parametrize("units", ["m", "mm", "cm"])
def test_trc_round_trip(tmp_path, units):
    traj = _markers()
    write_trc(tmp_path / "a.trc", traj, units=units)
    back = read_trc(tmp_path / "a.trc")
    assert back.labels == traj.labels and back.frame_rate == 120.0 and back.units == units
    np.testing.assert_array_equal(back.frames, [7, 8, 9, 10, 11, 12])
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(traj.positions))
    if units == "m":
        np.testing.assert_array_equal(back.positions, traj.positions)
        np.testing.assert_array_equal(back.times, traj.times)
    else:
        np.testing.assert_allclose(back.positions, traj.positions, rtol=1e-15, atol=1e-15)


def test_trc_reads_nan_text_and_tolerates_trailing_tabs():
    text = format_trc(_markers(frames=2, markers=3), "mm")
    lines = text.splitlines()
    fields = lines[6].split("\t")
    fields[2:5] = ["NaN", "NaN", "NaN"]
    lines[6] = "\t".join(fields) + "\t\t"
    back = parse_trc("\n".join(lines), "x.trc")
    assert np.isnan(back.positions[0, 0]).all() and np.isfinite(back.positions[0, 1]).all()


@pytest.mark.parametrize(("edit", "line", "message"), [
    (lambda ls: ls.__setitem__(4, "\t".join(ls[4].split("\t")[:-3])), 5, "missing columns"),
    (lambda ls: ls.__setitem__(7, "\t".join(ls[7].split("\t")[:-2])), 8, "missing columns"),
    (lambda ls: ls.__setitem__(3, ls[3].replace("M01", "")), 4, "names 3 markers"),
    (lambda ls: ls.__setitem__(1, ls[1].replace("Units", "Unit")), 2, "'Units' is missing"),
    (lambda ls: ls.__setitem__(2, ls[2].replace("\tmm\t", "\tinch\t")), 3, "Units must be"),
    (lambda ls: ls.__setitem__(8, ls[8].replace("\t", "\tx", 3)), 9, "is not a number"),
    (lambda ls: ls.__setitem__(8, "2.5" + ls[8][1:]), 9, "not an integer"),
    (lambda ls: ls.__delitem__(slice(9, None)), 9, "truncated"),
    (lambda ls: ls.__setitem__(0, "Frame#"), 1, "not a TRC file"),
])
def test_trc_errors_name_the_file_and_line(tmp_path, edit, line, message):
    lines = format_trc(_markers(), "mm").splitlines()
    edit(lines)
    path = tmp_path / "bad.trc"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as err:
        read_trc(path)
    assert err.value.where == f"{path}:{line}", str(err.value)
    assert message in err.value.what, str(err.value)


@FUZZ
@given(st.binary(max_size=600))
def test_trc_random_bytes_only_ever_raise_input_errors(tmp_path_factory, data):
    path = tmp_path_factory.getbasetemp() / "fuzz.trc"
    path.write_bytes(data)
    try:
        read_trc(path)
    except InputError:
        pass


@FUZZ
@given(st.data())
def test_trc_damaged_lines_only_ever_raise_input_errors(data):
    lines = format_trc(_markers(frames=3, markers=2), "mm").splitlines()
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(lines) - 1))
        action = data.draw(st.sampled_from(("delete", "duplicate", "replace", "field")))
        if action == "delete" and len(lines) > 1:
            del lines[i]
        elif action == "duplicate":
            lines.insert(i, lines[i])
        elif action == "replace":
            lines[i] = data.draw(st.text(max_size=30))
        else:
            fields = lines[i].split("\t")
            k = data.draw(st.integers(0, len(fields) - 1))
            fields[k] = data.draw(st.sampled_from(("", "NaN", "inf", "-1", "1e999", "x", "99999999999", "\t")))
            lines[i] = "\t".join(fields)
    try:
        parse_trc("\n".join(lines), "fuzz.trc")
    except InputError as err:
        assert err.where.startswith("fuzz.trc")


# ----------------------------------------------------------------------------------------------
# C3D (through the c3d package)

def test_c3d_round_trip_in_float32(tmp_path):
    traj = _markers()
    write_c3d(tmp_path / "a.c3d", traj)
    back = read_c3d(tmp_path / "a.c3d")
    assert back.labels == traj.labels and back.frame_rate == 120.0 and back.units == "mm"
    np.testing.assert_array_equal(back.frames, traj.frames)
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(traj.positions))
    np.testing.assert_allclose(back.positions, traj.positions, rtol=0, atol=2e-7)  # float32 millimetres
    write_c3d(tmp_path / "m.c3d", traj, units="m")
    assert read_c3d(tmp_path / "m.c3d").units == "m"
    np.testing.assert_allclose(read_c3d(tmp_path / "m.c3d").positions, traj.positions, rtol=0, atol=2e-7)


def test_c3d_damaged_files_are_input_errors(tmp_path):
    traj = _markers(frames=40)
    write_c3d(tmp_path / "a.c3d", traj)
    data = (tmp_path / "a.c3d").read_bytes()
    (tmp_path / "short.c3d").write_bytes(data[:len(data) - 700])
    with pytest.raises(InputError, match="truncated"):
        read_c3d(tmp_path / "short.c3d")
    (tmp_path / "tiny.c3d").write_bytes(data[:300])
    with pytest.raises(InputError, match="not a C3D file"):
        read_c3d(tmp_path / "tiny.c3d")
    with pytest.raises(InputError, match="file not found"):
        read_c3d(tmp_path / "none.c3d")


@FUZZ
@given(st.data())
def test_c3d_corrupted_bytes_only_ever_raise_input_errors(tmp_path_factory, data):
    base = tmp_path_factory.getbasetemp()
    good = base / "good.c3d"
    if not good.exists():
        write_c3d(good, _markers(frames=12))
    raw = bytearray(good.read_bytes())
    for _ in range(data.draw(st.integers(1, 8))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        raw = raw[:data.draw(st.integers(0, len(raw)))]
    (base / "fuzz.c3d").write_bytes(bytes(raw))
    try:
        read_c3d(base / "fuzz.c3d")
    except InputError:
        pass
