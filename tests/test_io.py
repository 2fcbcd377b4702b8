"""Readers and writers of recon3d.io, on real files written in tmp_path (C3D through ezc3d)."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from recon3d.exceptions import InputError, Recon3dError, TrialError
from recon3d.io import (
    atomic_path,
    read_c3d,
    read_result_csv,
    read_trc,
    read_trial,
    write_c3d,
    write_mot,
    write_result_csv,
    write_trc,
)


def motion(n: int = 40, m: int = 5, seed: int = 0) -> np.ndarray:
    """Marker positions [m], shape (n, m, 3), with a few NaN gaps."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1.5, 1.5, (n, m, 3))
    xyz[5:9, 0] = np.nan
    xyz[0, m - 1] = np.nan
    xyz[-3:, 1] = np.nan
    return xyz


def raw_c3d(
    path: Path,
    labels: list[str],
    xyz: np.ndarray,
    unit: str = "mm",
    rate: float = 100.0,
    residuals: np.ndarray | None = None,
    params: dict[str, list[str]] | None = None,
) -> Path:
    """Write a C3D file straight with ezc3d; ``xyz`` (n, m, 3) is in ``unit``."""
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = [unit]
    for name, value in (params or {}).items():
        c3d.add_parameter("POINT", name, [tuple(value)])
    points = np.ones((4, len(labels), len(xyz)))
    points[:3] = xyz.transpose(2, 1, 0)
    c3d["data"]["points"] = points
    if residuals is not None:
        c3d["data"]["meta_points"] = {"residuals": residuals.T[np.newaxis]}
    c3d.write(str(path))
    return path


def assert_same(actual: np.ndarray, expected: np.ndarray, atol: float) -> None:
    """Equal NaN masks and close finite values."""
    np.testing.assert_array_equal(np.isnan(actual), np.isnan(expected))
    np.testing.assert_allclose(actual, expected, atol=atol, equal_nan=True)


LABELS = ["RASI", "LASI", "RKNE", "LKNE", "RANK"]


# --- C3D ---------------------------------------------------------------------------------


@pytest.mark.parametrize("unit", ["mm", "m"])
def test_c3d_round_trip(tmp_path: Path, unit: str) -> None:
    xyz = motion()
    path = tmp_path / "trial.c3d"
    write_c3d(path, LABELS, 100.0, xyz, unit=unit)
    trial = read_trial(path)
    assert trial.labels == tuple(LABELS)
    assert trial.meta["unit"] == unit and trial.meta["first_frame"] == 0
    np.testing.assert_allclose(trial.time, np.arange(40) / 100.0)
    assert_same(trial.positions, xyz, atol=1e-6)
    # the gaps are stored with residual -1 and zero coordinates, not as NaN
    raw = ezc3d.c3d(str(path))
    residuals = raw["data"]["meta_points"]["residuals"][0].T
    np.testing.assert_array_equal(residuals < 0, np.isnan(xyz).any(axis=2))


def test_c3d_in_cm_and_case_insensitive_suffix(tmp_path: Path) -> None:
    xyz = motion()
    path = raw_c3d(tmp_path / "trial.c3d", LABELS, np.nan_to_num(xyz) * 100, unit="cm")
    trial = read_trial(path.rename(tmp_path / "TRIAL.C3D"))
    expected = np.where(np.isnan(xyz), 0.0, xyz)
    expected[(expected == 0).all(axis=2)] = np.nan
    assert_same(trial.positions, expected, atol=1e-6)


def test_c3d_non_integer_rate_and_first_frame(tmp_path: Path) -> None:
    rate = 69.99261474609375
    time = (704 + np.arange(40)) / rate
    xyz = motion()
    path = tmp_path / "t.c3d"
    write_c3d(path, LABELS, time, xyz)
    trial = read_c3d(path)
    assert trial.meta["first_frame"] == 704
    assert trial.meta["rate"] == pytest.approx(rate, rel=1e-7)
    np.testing.assert_allclose(trial.time, time, rtol=1e-7)
    assert_same(trial.positions, xyz, atol=1e-6)


def test_c3d_more_than_255_labels(tmp_path: Path) -> None:
    labels = [f"M{i:03d}" for i in range(300)]
    xyz = motion(n=6, m=300)
    path = tmp_path / "many.c3d"
    write_c3d(path, labels, 50.0, xyz, unit="m")
    assert "LABELS2" in ezc3d.c3d(str(path))["parameters"]["POINT"]
    trial = read_c3d(path)
    assert trial.labels == tuple(labels)
    assert_same(trial.positions, xyz, atol=1e-6)


def test_c3d_prefixes_duplicates_and_skipped_points(tmp_path: Path) -> None:
    labels = ["Bob:RASI ", " Bob:LASI", "Ann:RASI", "LHipAngles", "*12", "RKNE"]
    xyz = np.arange(1.0, 1 + 4 * 6 * 3).reshape(4, 6, 3)
    params = {"ANGLES": ["LHipAngles"]}
    trial = read_c3d(raw_c3d(tmp_path / "p.c3d", labels, xyz, params=params))
    assert trial.labels == ("RASI_1", "LASI", "RASI_2", "RKNE")
    assert trial.meta["raw_labels"] == ("Bob:RASI", " Bob:LASI", "Ann:RASI", "RKNE")
    assert trial.meta["prefixes"] == ["Ann:", "Bob:"]
    assert trial.meta["duplicates"] == {"RASI": ["RASI_1", "RASI_2"]}
    assert trial.meta["skipped"] == ("LHipAngles",)
    assert trial.meta["unlabelled"] == 1
    np.testing.assert_allclose(trial.positions, xyz[:, [0, 1, 2, 5]] / 1000, rtol=1e-6)


def test_c3d_zero_point_and_negative_residual_are_missing(tmp_path: Path) -> None:
    xyz = np.full((3, 2, 3), 10.0)
    xyz[1, 0] = 0.0  # exact (0, 0, 0): missing
    xyz[2, 1] = [0.0, 0.0, 5.0]  # one zero coordinate: a real point
    residuals = np.zeros((3, 2))
    residuals[0, 1] = -1.0
    trial = read_c3d(raw_c3d(tmp_path / "z.c3d", ["A", "B"], xyz, residuals=residuals))
    expected = np.array([[1, 0], [0, 1], [1, 1]], dtype=bool)
    np.testing.assert_array_equal(np.isfinite(trial.positions).all(axis=2), expected)
    np.testing.assert_allclose(trial.positions[2, 1], [0.0, 0.0, 0.005])


def ezc3d_markers(path: Path) -> tuple[list[str], np.ndarray]:
    """The labels and the points [m] (n, m, 3) of a C3D file as ezc3d reads them (NaN, a negative
    residual or exactly (0, 0, 0) = missing): the reference of the NumPy reader."""
    c3d = ezc3d.c3d(str(path))
    point = c3d["parameters"]["POINT"]
    scale = {"mm": 1e-3, "m": 1.0}[point["UNITS"]["value"][0]]
    xyz = c3d["data"]["points"][:3].transpose(2, 1, 0) * scale
    xyz[(xyz == 0).all(axis=2)] = np.nan
    xyz[np.isnan(xyz).any(axis=2)] = np.nan
    return list(point["LABELS"]["value"]), xyz


def with_analogs(path: Path, n: int, channels: int = 3, ratio: int = 10, seed: int = 2) -> Path:
    """An ezc3d-written 100 Hz float C3D (mm) with NaN gaps, points given residual -1, and
    ``channels`` analog channels at ``ratio`` samples per frame (interleaved in each frame)."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1500, 1500, (n, 5, 3))
    xyz[3:7, 1] = np.nan
    residuals = np.zeros((n, 5))
    residuals[10:12, 3] = -1.0
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(LABELS)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c3d["parameters"]["ANALOG"]["RATE"]["value"] = [100.0 * ratio]
    c3d["parameters"]["ANALOG"]["LABELS"]["value"] = tuple(f"A{k}" for k in range(channels))
    c3d["parameters"]["ANALOG"]["USED"]["value"] = [channels]
    points = np.ones((4, 5, n))
    points[:3] = xyz.transpose(2, 1, 0)
    c3d["data"]["points"] = points
    c3d["data"]["meta_points"] = {"residuals": residuals.T[np.newaxis]}
    c3d["data"]["analogs"] = rng.normal(0, 100, (1, channels, n * ratio))
    c3d.write(str(path))
    return path


def rewritten(source: Path, path: Path, *, int_scale: float | None = None, dec: bool = False) -> Path:
    """``source`` (an Intel float C3D) stored as int16 values times ``int_scale`` (POINT:SCALE
    and the header's scale made positive; residual word: a camera mask and residual, or -1) or
    as a DEC file (processor type 85, every float of the header, parameters and data block in
    DEC format); ezc3d reads both."""
    from recon3d.io.c3d import _INTEL, _Parameters

    data = bytearray(source.read_bytes())
    start = (data[0] - 1) * 512
    offset = (struct.unpack_from("<H", data, 16)[0] - 1) * 512
    parameters = _Parameters(bytes(data[start:offset]), _INTEL)
    n_frames = parameters.records[("POINT", "FRAMES")]
    n = struct.unpack_from("<H", data, start + n_frames.at)[0]
    m, analog = struct.unpack_from("<2H", data, 2)
    block = np.frombuffer(bytes(data[offset:]), "<f4", n * (4 * m + analog)).reshape(n, -1)
    floats = [12, 20] + [start + r.at + 4 * k for r in parameters.records.values() if r.kind == 4
                         for k in range(r.count)]
    if int_scale is not None:
        ints = np.rint(np.nan_to_num(block)).astype("<i2")  # analog samples
        points = block[:, : 4 * m].reshape(n, m, 4)
        invalid = (points[..., 3] < 0) | np.isnan(points[..., :3]).any(axis=2)
        stored = ints[:, : 4 * m].reshape(n, m, 4)
        stored[..., :3] = np.rint(np.nan_to_num(points[..., :3]) / int_scale)
        stored[..., 3] = np.where(invalid, -1, 0x0305)
        at = start + parameters.records[("POINT", "SCALE")].at
        for position in (12, at):
            struct.pack_into("<f", data, position, int_scale)
        return _write(path, bytes(data[:offset]) + ints.tobytes())
    assert dec
    data[start + 3] = 85
    for position in floats:
        (value,) = struct.unpack_from("<f", data, position)
        lo, hi = struct.unpack("<2H", struct.pack("<f", 4 * value))
        struct.pack_into("<2H", data, position, hi, lo)
    block = block.copy()  # DEC floats have no NaN: a NaN point becomes (0, 0, 0), residual -1
    points = block[:, : 4 * m].reshape(n, m, 4)
    points[np.isnan(points).any(axis=2)] = (0.0, 0.0, 0.0, -1.0)
    words = (block * 4).astype("<f4").view("<u2").reshape(n, -1, 2)[..., ::-1]
    return _write(path, bytes(data[:offset]) + np.ascontiguousarray(words).tobytes())


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("storage", ["float", "int16", "dec"])
def test_numpy_reader_matches_ezc3d(tmp_path: Path, storage: str) -> None:
    """Float (Intel), int16 with a scale factor and DEC-float files with gaps, invalid residuals
    and interleaved analog samples: the positions equal ezc3d's bit for bit, NaN masks too."""
    path = with_analogs(tmp_path / "float.c3d", 60)
    if storage == "int16":
        path = rewritten(path, tmp_path / "int.c3d", int_scale=0.1)
    elif storage == "dec":
        path = rewritten(path, tmp_path / "dec.c3d", dec=True)
    labels, expected = ezc3d_markers(path)
    trial = read_c3d(path)
    assert list(trial.labels) == labels == LABELS
    assert trial.meta["rate"] == 100.0
    assert np.isnan(expected[3:7, 1]).all() and np.isnan(expected[10:12, 3]).all()
    assert_same(trial.positions, expected, atol=0)
    if storage == "int16":  # the values are the stored integers times the scale
        truth = read_c3d(tmp_path / "float.c3d").positions
        assert np.nanmax(np.abs(trial.positions - truth)) <= 1.01 * 0.05e-3  # half a step


def test_int16_c3d_with_a_scale_that_is_no_number(tmp_path: Path) -> None:
    from recon3d.io.c3d import _INTEL, _Parameters

    data = bytearray(valid_c3d(tmp_path / "t.c3d").read_bytes())
    start = (data[0] - 1) * 512
    section = bytes(data[start : (struct.unpack_from("<H", data, 16)[0] - 1) * 512])
    struct.pack_into("<f", data, start + _Parameters(section, _INTEL).records[("POINT", "SCALE")].at,
                     float("nan"))
    with pytest.raises(Recon3dError, match=r"n\.c3d: corrupt C3D file \(POINT:SCALE nan\)"):
        read_c3d(_write(tmp_path / "n.c3d", bytes(data)))


def test_mips_c3d_is_a_clean_error(tmp_path: Path) -> None:
    data = bytearray(valid_c3d(tmp_path / "t.c3d").read_bytes())
    data[(data[0] - 1) * 512 + 3] = 86
    path = _write(tmp_path / "mips.c3d", bytes(data))
    with pytest.raises(Recon3dError, match=r"mips\.c3d: .*MIPS \(big-endian\).*not supported"):
        read_c3d(path)


# --- TRC ---------------------------------------------------------------------------------


@pytest.mark.parametrize("unit", ["mm", "m", "cm"])
def test_trc_round_trip(tmp_path: Path, unit: str) -> None:
    xyz = motion()
    time = np.arange(40) / 120.0
    path = tmp_path / "t.trc"
    write_trc(path, LABELS, time, xyz, unit=unit)
    trial = read_trial(path)
    assert trial.labels == tuple(LABELS)
    assert trial.meta["unit"] == unit and trial.meta["rate"] == pytest.approx(120.0)
    np.testing.assert_allclose(trial.time, time)
    assert_same(trial.positions, xyz, atol=1e-9)


TRC_HEAD = (
    "PathFileType\t4\t(X/Y/Z)\thand.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\n"
    "100\t100\t3\t2\t{unit}\t100\n"
    "Frame#\tTime\tS:A\t\t\tB\t\t\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
    "\n"
)


def write_text(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("end", ["", "\t"])
def test_trc_by_hand_with_gaps_and_short_rows(tmp_path: Path, end: str) -> None:
    rows = [
        "1\t0.00\t1\t2\t3\t4\t5\t6",
        "2\t0.01\t\t\t\t4\t5\t6",  # A missing
        "3\t0.02\t7\t8\t9",  # B missing: the row stops early
    ]
    text = TRC_HEAD.format(unit="mm") + "".join(row + end + "\n" for row in rows)
    trial = read_trc(write_text(tmp_path / "hand.trc", text))
    assert trial.labels == ("A", "B") and trial.meta["prefixes"] == ["S:"]
    expected = np.array(
        [[[1, 2, 3], [4, 5, 6]], [[np.nan] * 3, [4, 5, 6]], [[7, 8, 9], [np.nan] * 3]]
    )
    assert_same(trial.positions, expected / 1000, atol=1e-12)
    np.testing.assert_allclose(trial.time, [0.0, 0.01, 0.02])


def test_trc_names_one_column_apart(tmp_path: Path) -> None:
    """Mokka-style header: the names every other column, an extra leading tab on line 5."""
    head = (
        TRC_HEAD.format(unit="m")
        .replace("S:A\t\t\tB\t\t", "\tA\t\tB")
        .replace("\t\tX1", "\t\t\tX1")
    )
    trial = read_trc(write_text(tmp_path / "m.trc", head + "1\t0\t1\t2\t3\tNaN\tNaN\tNaN\n"))
    assert trial.labels == ("A", "B")
    assert_same(trial.positions, np.array([[[1, 2, 3], [np.nan] * 3]]), atol=0)


# --- result tables -----------------------------------------------------------------------


def test_result_csv_schema_and_round_trip(tmp_path: Path) -> None:
    names = ["root_joint:x", "knee_angle_r", "ankle:qw"]
    time = np.array([0.0, 0.01, 0.02])
    q = np.array([[0.1, -0.5, 1.0], [np.nan] * 3, [0.3, 1 / 3, 0.5]])
    path = tmp_path / "r.csv"
    write_result_csv(path, time, q, names)
    lines = path.read_text().splitlines()
    assert lines[0] == "time,root_joint:x,knee_angle_r,ankle:qw"
    assert lines[2] == "0.01,,,"
    t, n, q2 = read_result_csv(path)
    assert n == names
    np.testing.assert_array_equal(t, time)
    np.testing.assert_array_equal(q2, q)


def test_mot_header_and_degrees(tmp_path: Path) -> None:
    path = tmp_path / "r.mot"
    values = np.array([[np.pi / 2, 0.25], [np.pi, 0.5]])
    write_mot(path, np.array([0.0, 0.01]), values, ["knee", "pelvis_tx"], [True, False])
    lines = path.read_text().splitlines()
    assert lines[:7] == [
        "r",
        "version=1",
        "nRows=2",
        "nColumns=3",
        "inDegrees=yes",
        "endheader",
        "time\tknee\tpelvis_tx",
    ]
    data = np.array([[float(v) for v in line.split("\t")] for line in lines[7:]])
    np.testing.assert_allclose(data, [[0.0, 90.0, 0.25], [0.01, 180.0, 0.5]])


# --- atomic output -----------------------------------------------------------------------


def test_atomic_path_leaves_nothing_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("partial")
        raise RuntimeError("boom")
    assert os.listdir(tmp_path) == ["out.csv"] and target.read_text() == "old"
    with pytest.raises(Recon3dError, match="values shape"):
        write_result_csv(target, np.zeros(2), np.zeros((3, 1)), ["a"])
    assert os.listdir(tmp_path) == ["out.csv"]


def test_writers_replace_and_leave_no_temporary(tmp_path: Path) -> None:
    xyz = motion(n=4, m=2)
    write_c3d(tmp_path / "a.C3D", ["A", "B"], 10.0, xyz)
    write_c3d(tmp_path / "a.C3D", ["A", "B"], 10.0, xyz + 1)
    write_trc(tmp_path / "a.trc", ["A", "B"], np.arange(4) / 10, xyz)
    assert sorted(os.listdir(tmp_path)) == ["a.C3D", "a.trc"]
    assert_same(read_c3d(tmp_path / "a.C3D").positions, xyz + 1, atol=1e-6)
    with pytest.raises(Recon3dError, match="needs the extension .c3d"):
        write_c3d(tmp_path / "a.dat", ["A", "B"], 10.0, xyz)


@pytest.mark.parametrize(
    "write",
    [
        lambda p: write_c3d(p / "x.c3d", ["A"], 10.0, np.zeros((2, 1, 3))),
        lambda p: write_trc(p / "x.trc", ["A"], np.arange(2.0), np.zeros((2, 1, 3))),
        lambda p: write_result_csv(p / "x.csv", np.zeros(1), np.zeros((1, 1)), ["a"]),
        lambda p: write_mot(p / "x.mot", np.zeros(1), np.zeros((1, 1)), ["a"], [True]),
    ],
)
def test_missing_destination_folder(tmp_path: Path, write) -> None:
    with pytest.raises(Recon3dError, match="folder .*nope does not exist"):
        write(tmp_path / "nope")


# --- bad input ---------------------------------------------------------------------------


def valid_c3d(path: Path) -> Path:
    write_c3d(path, LABELS, 100.0, motion())
    return path


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"gone\.c3d: not found") as err:
        read_trial(tmp_path / "gone.c3d")
    assert err.value.names == (str(tmp_path / "gone.c3d"),)
    with pytest.raises(Recon3dError, match=r"gone\.trc: not found"):
        read_trc(tmp_path / "gone.trc")


def test_unknown_extension(tmp_path: Path) -> None:
    with pytest.raises(Recon3dError, match=r"unsupported extension '\.csv' \(supported: \.c3d"):
        read_trial(write_text(tmp_path / "t.csv", "x"))


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "empty file"),
        (np.random.default_rng(1).bytes(4096), "not a C3D file"),
        (b"\x02\x50" + bytes(2000), "not a C3D file"),
    ],
)
def test_not_a_c3d(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.c3d"
    path.write_bytes(content)
    with pytest.raises(TrialError, match=f"bad.c3d: {message}") as err:
        read_trial(path)
    assert err.value.names == (str(path),)  # a trial error names its file


@pytest.mark.parametrize("keep", [100, 600, 1200, -500])
def test_truncated_c3d(tmp_path: Path, keep: int) -> None:
    data = valid_c3d(tmp_path / "t.c3d").read_bytes()
    path = tmp_path / "cut.c3d"
    path.write_bytes(data[:keep])
    with pytest.raises(TrialError, match=r"cut\.c3d: (truncated|not a C3D|cannot read)"):
        read_c3d(path)


@pytest.mark.parametrize(
    "offset, value",
    # ezc3d 1.7.2 segfaults (the first four, 734) or never finishes (516: no POINT group; 794: an
    # ANALOG:RATE of 1e9) on these; the Python validation must reject them first.
    [(540, 248), (700, 244), (1016, 255), (1086, 128), (516, 6), (734, 4), (794, 78)],
)
def test_corrupt_parameter_section(tmp_path: Path, offset: int, value: int) -> None:
    """Single-byte corruptions that make ezc3d 1.7.2 segfault: read_c3d must survive them."""
    path = tmp_path / "c.c3d"
    write_c3d(path, list("ABCDE"), 100.0, np.ones((40, 5, 3)))
    data = bytearray(path.read_bytes())
    data[offset] = value
    path.write_bytes(bytes(data))
    try:
        read_c3d(path)
    except Recon3dError as err:
        assert str(err).startswith(str(path))


def test_every_single_byte_corruption_of_the_parameter_section(tmp_path: Path) -> None:
    """Each byte of the parameter section and of the header's words set to 2, 128 or 255 (type,
    dimension, length, sign, count and scale bytes all hit): read_c3d returns or raises
    Recon3dError, and never crashes, hangs or warns (all files read in one child process that
    turns warnings into errors, which must exit normally)."""
    path = tmp_path / "c.c3d"
    write_c3d(path, list("ABCDE"), 100.0, np.ones((40, 5, 3)))
    data = path.read_bytes()
    start = (data[0] - 1) * 512
    end = start + 512 * data[start + 2]
    files = []
    for offset in [*range(24), *range(start, end)]:
        for value in (2, 128, 255):
            if data[offset] != value:
                corrupt = bytearray(data)
                corrupt[offset] = value
                files.append(tmp_path / f"{offset}_{value}.c3d")
                files[-1].write_bytes(bytes(corrupt))
    child = (
        "import sys\n"
        "from recon3d.exceptions import Recon3dError\n"
        "from recon3d.io import read_c3d\n"
        "for line in sys.stdin:\n"
        "    try:\n"
        "        read_c3d(line.strip())\n"
        "    except Recon3dError:\n"
        "        pass\n"
        "print('done')\n"
    )
    done = subprocess.run([sys.executable, "-W", "error", "-c", child],
                          input="\n".join(map(str, files)),
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0 and done.stdout.strip() == "done", done.stderr[-2000:]


def test_c3d_without_frames(tmp_path: Path) -> None:
    """ezc3d cannot write zero frames: patch the header's last frame to first - 1."""
    data = bytearray(valid_c3d(tmp_path / "t.c3d").read_bytes())
    words = list(struct.unpack("<12H", data[:24]))
    words[4] = words[3] - 1
    data[:24] = struct.pack("<12H", *words)
    path = tmp_path / "empty.c3d"
    path.write_bytes(bytes(data))
    with pytest.raises(Recon3dError, match=r"empty\.c3d: no frames"):
        read_c3d(path)


def test_unknown_units(tmp_path: Path) -> None:
    path = raw_c3d(tmp_path / "u.c3d", ["A"], np.ones((2, 1, 3)), unit="inch")
    with pytest.raises(Recon3dError, match=r"u\.c3d: unknown unit 'inch'"):
        read_c3d(path)
    trc = write_text(tmp_path / "u.trc", TRC_HEAD.format(unit="ft") + "1\t0\t1\t2\t3\n")
    with pytest.raises(Recon3dError, match=r"u\.trc: unknown unit 'ft'"):
        read_trc(trc)
    with pytest.raises(Recon3dError, match="unknown unit 'cm'"):
        write_c3d(tmp_path / "w.c3d", ["A"], 10.0, np.ones((2, 1, 3)), unit="cm")


def test_trc_without_data_rows(tmp_path: Path) -> None:
    path = write_text(tmp_path / "e.trc", TRC_HEAD.format(unit="mm"))
    with pytest.raises(Recon3dError, match=r"e\.trc: no data rows"):
        read_trc(path)


@pytest.mark.parametrize(
    "row, message",
    [
        ("2\t0.01\t1\tx\t3", "line 8: 'x' is not a number"),
        ("2\t0.01\t1\t2\t3\t4\t5\t6\t7", "line 8: 7 values for 2 markers"),
        ("2", "line 8: no time value"),
    ],
)
def test_malformed_trc_row(tmp_path: Path, row: str, message: str) -> None:
    text = TRC_HEAD.format(unit="mm") + "1\t0\t1\t2\t3\n" + row + "\n"
    with pytest.raises(Recon3dError, match=message):
        read_trc(write_text(tmp_path / "bad.trc", text))


def test_not_a_trc(tmp_path: Path) -> None:
    with pytest.raises(Recon3dError, match="not a TRC file"):
        read_trc(write_text(tmp_path / "x.trc", ""))


def test_writers_check_time(tmp_path: Path) -> None:
    with pytest.raises(Recon3dError, match="uniformly sampled"):
        write_c3d(tmp_path / "x.c3d", ["A"], np.array([0, 0.1, 0.3]), np.ones((3, 1, 3)))
    with pytest.raises(Recon3dError, match="times must increase"):
        write_trc(tmp_path / "x.trc", ["A"], np.zeros(2), np.ones((2, 1, 3)))
    assert not list(tmp_path.iterdir())


def test_bad_result_csv(tmp_path: Path) -> None:
    with pytest.raises(Recon3dError, match="header must start with 'time'"):
        read_result_csv(write_text(tmp_path / "a.csv", "x,y\n1,2\n"))
    with pytest.raises(Recon3dError, match="line 3: expected a time and 1 values"):
        read_result_csv(write_text(tmp_path / "b.csv", "time,a\n0,1\n0.1\n"))
