"""Every known bad input of a EuRoC folder (files, rows, units, timestamps, images), through the API and the CLI.

Each case corrupts one thing in a fresh copy of the real head (``tiny_euroc``)
and checks the one-line DatasetError: it names the file (and the 1-based row
where one applies) and says what is wrong. The CLI (``vio info``) must return 2
with a single error line on stderr and no traceback. Tolerated problems are
warnings: the folder still opens and the warning names what was dropped.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from vio.cli import main
from vio.datasets.euroc import open_euroc
from vio.errors import DatasetError

# ----------------------------------------------------------------------------- corruption helpers


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


def _data_rows(path: Path) -> list[int]:
    """0-based indices (into _lines) of the data rows."""
    return [i for i, ln in enumerate(_lines(path)) if ln.strip() and not ln.startswith("#")]


def _edit_row(path: Path, k: int, fn: Callable[[list[str]], list[str]]) -> int:
    """Apply ``fn`` to the comma-split fields of data row ``k``; return its 1-based line number."""
    lines = _lines(path)
    i = _data_rows(path)[k]
    fields = lines[i].rstrip("\r\n").split(",")
    new = ",".join(fn(fields)) + "\n"
    assert new != lines[i]
    lines[i] = new
    path.write_text("".join(lines))
    return i + 1


def _map_column(path: Path, col: int, fn: Callable[[str], str]) -> None:
    lines = _lines(path)
    out = []
    for ln in lines:
        if ln.startswith("#") or not ln.strip():
            out.append(ln)
            continue
        f = ln.rstrip("\r\n").split(",")
        f[col] = fn(f[col])
        out.append(",".join(f) + "\n")
    assert out != lines
    path.write_text("".join(out))


def _mav(root: Path) -> Path:
    return root / "mav0"


@dataclass(frozen=True)
class Case:
    """A corruption: ``apply(root) -> (path_arg, row)``; the error names ``file`` (relative to mav0) and ``fragment``."""

    apply: Callable[[Path], tuple[str, int | None]]
    file: str
    fragment: str


def _rm(rel: str) -> Callable[[Path], tuple[str, int | None]]:
    def apply(root: Path) -> tuple[str, int | None]:
        p = _mav(root) / rel
        assert p.exists()
        shutil.rmtree(p) if p.is_dir() else p.unlink()
        return str(root), None

    return apply


def _replace_text(rel: str, old: str, new: str, row: int | None) -> Callable[[Path], tuple[str, int | None]]:
    def apply(root: Path) -> tuple[str, int | None]:
        p = _mav(root) / rel
        text = p.read_text()
        assert old in text
        p.write_text(text.replace(old, new, 1))
        return str(root), row

    return apply


def _row_edit(rel: str, k: int, fn: Callable[[list[str]], list[str]]) -> Callable[[Path], tuple[str, int | None]]:
    def apply(root: Path) -> tuple[str, int | None]:
        return str(root), _edit_row(_mav(root) / rel, k, fn)

    return apply


def _swap_rows(rel: str, k: int, step: int = 1) -> Callable[[Path], tuple[str, int | None]]:
    """Swap data rows k and k+step (decreasing timestamp at row k+1)."""

    def apply(root: Path) -> tuple[str, int | None]:
        p = _mav(root) / rel
        lines = _lines(p)
        i, j = _data_rows(p)[k], _data_rows(p)[k + step]
        lines[i], lines[j] = lines[j], lines[i]
        p.write_text("".join(lines))
        return str(root), _data_rows(p)[k + 1] + 1

    return apply


def _shift_imu(offset_ns: int) -> Callable[[Path], tuple[str, int | None]]:
    def apply(root: Path) -> tuple[str, int | None]:
        _map_column(_mav(root) / "imu0" / "data.csv", 0, lambda t: str(int(t) + offset_ns))
        return str(root), None

    return apply


def _scale_imu(cols: range, factor: float, row: int | None = None) -> Callable[[Path], tuple[str, int | None]]:
    def apply(root: Path) -> tuple[str, int | None]:
        for c in cols:
            _map_column(_mav(root) / "imu0" / "data.csv", c, lambda v: repr(float(v) * factor))
        return str(root), row

    return apply


def _stamps(rel: str, fn: Callable[[int], str]) -> Callable[[Path], tuple[str, int | None]]:
    def apply(root: Path) -> tuple[str, int | None]:
        p = _mav(root) / rel
        _map_column(p, 0, lambda t: fn(int(t)))
        return str(root), _data_rows(p)[0] + 1

    return apply


def _image(k: int, cam: str, fn: Callable[[Path], None]) -> Callable[[Path], tuple[str, int | None]]:
    """Corrupt the image of data row k of ``cam``."""

    def apply(root: Path) -> tuple[str, int | None]:
        csv = _mav(root) / cam / "data.csv"
        name = _lines(csv)[_data_rows(csv)[k]].strip().split(",")[1]
        path = _mav(root) / cam / "data" / name
        before = path.read_bytes()
        fn(path)
        assert not path.exists() or path.read_bytes() != before
        return str(root), None

    return apply


def _resize(path: Path) -> None:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(path), cv2.resize(img, (640, 480)))


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:20000])


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _not_image(path: Path) -> None:
    path.write_text("this is not an image\n")


def _no_common_stamps(root: Path) -> tuple[str, int | None]:
    _map_column(_mav(root) / "cam1" / "data.csv", 0, lambda t: str(int(t) + 7))
    return str(root), None


def _placeholder(root: Path) -> tuple[str, int | None]:
    return "PATH_TO_DATASET/V1_01_easy", None


def _nonexistent(root: Path) -> tuple[str, int | None]:
    return str(root / "does_not_exist"), None


def _no_mav0(root: Path) -> tuple[str, int | None]:
    empty = root.parent / "empty_folder"
    empty.mkdir()
    return str(empty), None


def _csv_is_folder(root: Path) -> tuple[str, int | None]:
    p = _mav(root) / "cam0" / "data.csv"
    p.unlink()
    p.mkdir()
    return str(root), None


def _header_only(root: Path) -> tuple[str, int | None]:
    p = _mav(root) / "imu0" / "data.csv"
    p.write_text(_lines(p)[0])
    return str(root), None


# (case id) -> Case. `file` is relative to mav0 ("" = the path given).
ERROR_CASES: dict[str, Case] = {
    "unexpanded_placeholder": Case(_placeholder, "PATH_TO_DATASET", "unexpanded placeholder 'PATH_TO_DATASET'"),
    "missing_dataset_folder": Case(_nonexistent, "does_not_exist", "dataset folder not found"),
    "folder_without_mav0": Case(_no_mav0, "empty_folder/mav0", "expected the EuRoC layout"),
    "missing_cam1_folder": Case(_rm("cam1"), "cam1", "folder not found"),
    "missing_cam0_image_folder": Case(_rm("cam0/data"), "cam0/data", "folder not found"),
    "missing_imu_csv": Case(_rm("imu0/data.csv"), "imu0/data.csv", "file not found"),
    "missing_cam0_csv": Case(_rm("cam0/data.csv"), "cam0/data.csv", "file not found"),
    "cam_csv_is_a_folder": Case(_csv_is_folder, "cam0/data.csv", "is a folder"),
    "missing_cam0_sensor_yaml": Case(_rm("cam0/sensor.yaml"), "cam0/sensor.yaml", "calibration file not found"),
    "missing_imu_sensor_yaml": Case(_rm("imu0/sensor.yaml"), "imu0/sensor.yaml", "calibration file not found"),
    "malformed_cam1_sensor_yaml": Case(
        _replace_text("cam1/sensor.yaml", "resolution: [752, 480]", "resolution: [752, 480", 18), "cam1/sensor.yaml",
        "malformed sensor.yaml"),
    "sensor_yaml_missing_key": Case(
        _replace_text("imu0/sensor.yaml", "gyroscope_random_walk", "gyro_walk", None), "imu0/sensor.yaml",
        "missing key 'gyroscope_random_walk'"),
    "extrinsic_not_se3": Case(
        _replace_text("cam0/sensor.yaml", "0.0, 0.0, 0.0, 1.0]", "-0.28, -0.36, 0.0, 1.0]", 7), "cam0/sensor.yaml",
        "last row must be [0, 0, 0, 1]"),
    "imu_row_wrong_column_count": Case(_row_edit("imu0/data.csv", 50, lambda f: f[:-1]), "imu0/data.csv",
                                       "expected 7 columns, found 6"),
    "imu_row_extra_column": Case(_row_edit("imu0/data.csv", 51, lambda f: f + ["1.0"]), "imu0/data.csv",
                                 "expected 7 columns, found 8"),
    "imu_non_number": Case(_row_edit("imu0/data.csv", 60, lambda f: f[:3] + ["abc"] + f[4:]), "imu0/data.csv",
                           "not a number: 'abc'"),
    "imu_nan_gyro": Case(_row_edit("imu0/data.csv", 70, lambda f: f[:1] + ["nan"] + f[2:]), "imu0/data.csv",
                         "NaN or inf"),
    "imu_inf_acc": Case(_row_edit("imu0/data.csv", 71, lambda f: f[:5] + ["inf"] + f[6:]), "imu0/data.csv",
                        "NaN or inf"),
    # a row 100 ms out of order (two adjacent rows swapped are sorted with a warning: tests/test_streams_reader.py)
    "imu_decreasing_timestamps": Case(_swap_rows("imu0/data.csv", 80, 20), "imu0/data.csv", "decreasing timestamps"),
    "imu_non_integer_timestamp": Case(_row_edit("imu0/data.csv", 90, lambda f: ["12x4"] + f[1:]), "imu0/data.csv",
                                      "not an integer number of nanoseconds"),
    "cam_row_wrong_column_count": Case(_row_edit("cam0/data.csv", 3, lambda f: f[:1]), "cam0/data.csv",
                                       "expected 2 columns, found 1"),
    "cam_non_integer_timestamp": Case(_row_edit("cam1/data.csv", 4, lambda f: ["abc"] + f[1:]), "cam1/data.csv",
                                      "not an integer number of nanoseconds"),
    "cam_decreasing_timestamps": Case(_swap_rows("cam1/data.csv", 5), "cam1/data.csv", "decreasing timestamps"),
    "empty_imu_csv": Case(_header_only, "imu0/data.csv", "no data rows"),
    "image_missing_on_disk": Case(_image(6, "cam1", Path.unlink), "cam1/data.csv", "is missing on disk"),
    "first_image_wrong_size": Case(_image(0, "cam0", _resize), "cam0/data/", "image is 640x480 px"),
    "first_image_empty_file": Case(_image(0, "cam1", _empty), "cam1/data/", "image file is empty"),
    "no_common_stereo_stamps": Case(_no_common_stamps, "cam1/data.csv", "no timestamp in common with cam0"),
    "imu_shifted_1000_s": Case(_shift_imu(1000 * 10**9), "imu0/data.csv", "IMU does not cover the image time span"),
    "imu_in_g": Case(_scale_imu(range(4, 7), 1 / 9.81), "imu0/data.csv", "accelerations look like g"),
    "imu_stamps_in_us": Case(_stamps("imu0/data.csv", lambda t: str(t // 1000)), "imu0/data.csv",
                             "timestamps look like us, not ns"),
    "cam_stamps_in_ms": Case(_stamps("cam0/data.csv", lambda t: str(t // 10**6)), "cam0/data.csv",
                             "timestamps look like ms, not ns"),
    "header_declares_us": Case(_replace_text("imu0/data.csv", "#timestamp [ns]", "#timestamp [us]", None),
                               "imu0/data.csv", "the header declares timestamps in [us]"),
    "cam_stamps_in_us": Case(_stamps("cam1/data.csv", lambda t: str(t // 1000)), "cam1/data.csv",
                             "timestamps look like us, not ns"),
    "cam_stamps_in_seconds": Case(_stamps("cam0/data.csv", lambda t: f"{t // 10**9}.{t % 10**9:09d}"), "cam0/data.csv",
                                  "read as seconds it is"),
}

# Errors that only decoding finds (the middle of the sequence): API frame(i) and `vio info --check-images`.
DECODE_CASES: dict[str, tuple[Callable[[Path], None], str]] = {
    "wrong_size": (_resize, "image is 640x480 px, the calibration"),
    "corrupt_png_crc": (_flip_byte, "corrupt PNG (CRC error"),
    "truncated_png": (_truncate, "truncated PNG"),
    "empty_file": (_empty, "image file is empty"),
    "not_an_image": (_not_image, "not a decodable image"),
}


def _expected_prefix(root: Path, case: Case, row: int | None) -> str:
    base = str(_mav(root) / case.file) if not case.file.startswith(("PATH_TO", "does_not", "empty_folder")) else case.file
    return base + (f":{row}:" if row is not None else "")


@pytest.mark.parametrize("name", sorted(ERROR_CASES))
def test_bad_input_raises_a_one_line_dataset_error_naming_file_and_row(name: str, tiny_euroc: Path) -> None:
    case = ERROR_CASES[name]
    open_euroc(tiny_euroc)  # the clean copy opens
    arg, row = case.apply(tiny_euroc)
    with pytest.raises(DatasetError) as exc:
        open_euroc(arg)
    msg = str(exc.value)
    assert "\n" not in msg
    assert case.fragment in msg, msg
    assert case.file in msg, msg
    if row is not None:
        assert f":{row}: " in msg, msg
    if not case.file.startswith(("PATH_TO", "does_not", "empty_folder")):
        assert msg.startswith(_expected_prefix(tiny_euroc, case, row)), msg


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, list[str]]:
    rc = main(argv)
    out, err = capsys.readouterr()
    errors = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("WARNING:")]
    return rc, out, errors


@pytest.mark.parametrize("name", sorted(ERROR_CASES))
def test_vio_info_on_bad_input_exits_2_with_one_error_line(name: str, tiny_euroc: Path, capsys: pytest.CaptureFixture[str]) -> None:
    case = ERROR_CASES[name]
    arg, row = case.apply(tiny_euroc)
    rc, out, errors = _cli(["info", arg], capsys)
    assert rc == 2
    assert out == ""
    assert len(errors) == 1, errors
    assert errors[0].startswith("vio info: error: ")
    assert case.fragment in errors[0] and case.file in errors[0]
    if row is not None:
        assert f":{row}: " in errors[0]
    assert "Traceback" not in errors[0]


@pytest.mark.parametrize("name", sorted(DECODE_CASES))
@pytest.mark.parametrize("cam", [0, 1])
def test_a_bad_image_mid_sequence_fails_on_decode_naming_the_file(name: str, cam: int, tiny_euroc: Path) -> None:
    fn, fragment = DECODE_CASES[name]
    seq = open_euroc(tiny_euroc)
    path = seq.image_path(cam, 5)
    seq.frame(5)  # fine before
    before = path.read_bytes()
    fn(path)
    assert path.read_bytes() != before
    seq = open_euroc(tiny_euroc)  # opens: only decoding finds it
    seq.frame(4)
    with pytest.raises(DatasetError) as exc:
        seq.frame(5)
    assert str(exc.value).startswith(f"{path}: ")
    assert fragment in str(exc.value)
    with pytest.raises(DatasetError):
        list(seq.frames())


@pytest.mark.parametrize("name", sorted(DECODE_CASES))
def test_vio_info_check_images_reports_a_bad_image(name: str, tiny_euroc: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fn, fragment = DECODE_CASES[name]
    path = open_euroc(tiny_euroc).image_path(1, 7)
    fn(path)
    rc, out, errors = _cli(["info", str(tiny_euroc)], capsys)
    assert rc == 0  # not decoded without --check-images
    rc, out, errors = _cli(["info", str(tiny_euroc), "--check-images"], capsys)
    assert rc == 2 and out == ""
    assert errors == [f"vio info: error: {path}: " + errors[0].split(f"{path}: ", 1)[1]]
    assert fragment in errors[0]


# ----------------------------------------------------------------------------- tolerated problems (warnings)


def _warn_cases() -> dict[str, tuple[Callable[[Path], None], str, Callable[..., None]]]:
    """name -> (corrupt(root), warning fragment, check(seq, clean_seq))."""

    def dup_imu(root: Path) -> None:
        p = _mav(root) / "imu0" / "data.csv"
        lines = _lines(p)
        i = _data_rows(p)[40]
        lines.insert(i + 1, lines[i])
        p.write_text("".join(lines))

    def near_dup_imu(root: Path) -> None:
        p = _mav(root) / "imu0" / "data.csv"
        lines = _lines(p)
        i = _data_rows(p)[40]
        f = lines[i].split(",")
        f[0] = str(int(f[0]) + 100)
        lines.insert(i + 1, ",".join(f))
        p.write_text("".join(lines))

    def dup_cam(root: Path) -> None:
        for cam in ("cam0", "cam1"):
            p = _mav(root) / cam / "data.csv"
            lines = _lines(p)
            i = _data_rows(p)[3]
            lines.insert(i + 1, lines[i])
            p.write_text("".join(lines))

    def drop_cam1_row(root: Path) -> None:
        p = _mav(root) / "cam1" / "data.csv"
        lines = _lines(p)
        rows = _data_rows(p)
        del lines[rows[5]]
        del lines[rows[0]]
        p.write_text("".join(lines))

    def rename_image(root: Path) -> None:
        p = _mav(root) / "cam0" / "data.csv"
        lines = _lines(p)
        i = _data_rows(p)[2]
        t, name = lines[i].strip().split(",")
        (_mav(root) / "cam0" / "data" / name).rename(_mav(root) / "cam0" / "data" / "frame_0002.png")
        lines[i] = f"{t},frame_0002.png\n"
        p.write_text("".join(lines))

    def drop_frames(root: Path) -> None:
        for cam in ("cam0", "cam1"):
            p = _mav(root) / cam / "data.csv"
            lines = _lines(p)
            rows = _data_rows(p)
            for i in sorted((rows[4], rows[5]), reverse=True):
                del lines[i]
            p.write_text("".join(lines))

    def imu_gap(root: Path) -> None:
        p = _mav(root) / "imu0" / "data.csv"
        lines = _lines(p)
        rows = _data_rows(p)
        del lines[rows[60] : rows[80]]
        p.write_text("".join(lines))

    def imu_50hz(root: Path) -> None:
        p = _mav(root) / "imu0" / "data.csv"
        lines = _lines(p)
        rows = set(_data_rows(p))
        keep = [ln for i, ln in enumerate(lines) if i not in rows or (i - min(rows)) % 4 == 0]
        p.write_text("".join(keep))

    def gyro_deg(root: Path) -> None:
        _scale_imu(range(1, 4), 180 / np.pi)(root)

    def check_dup_imu(seq, clean) -> None:
        assert len(seq.imu) == len(clean.imu) and seq.imu_stats.duplicates == 1

    def check_dup_cam(seq, clean) -> None:
        assert len(seq) == len(clean) and seq.cam_stats[0].duplicates == 1

    def check_unpaired(seq, clean) -> None:
        # the first left image has no partner before the stereo stream starts: dropped; the one inside the
        # stream stays a frame, tracked on the left image (no right image)
        assert len(seq) == len(clean) - 1
        assert len(seq.unpaired_t_ns[0]) == 2 and len(seq.unpaired_t_ns[1]) == 0
        left_only = [i for i in range(len(seq)) if seq.cam_files[1][i] is None]
        assert [int(seq.frame_t_ns[i]) for i in left_only] == [int(clean.frame_t_ns[5])]
        assert seq.frame(left_only[0]).right is None
        for i in range(len(seq)):  # paired by timestamp, not by row: right image has the same stamp
            if i not in left_only:
                assert seq.image_path(1, i).stem == str(seq.frame_t_ns[i]) == seq.image_path(0, i).stem

    def check_renamed(seq, clean) -> None:
        assert seq.image_path(0, 2).name == "frame_0002.png"
        assert seq.frame(2).left.shape == (480, 752) and seq.frame_t_ns[2] == clean.frame_t_ns[2]

    def check_dropped(seq, clean) -> None:
        assert len(seq) == len(clean) - 2
        assert [g.index for g in seq.frame_gaps] == [4]

    def check_gap(seq, clean) -> None:
        assert len(seq.imu_stats.gaps) == 1 and seq.imu_stats.gaps[0].dt_ns > 90_000_000

    def check_50hz(seq, clean) -> None:
        assert 45 < seq.imu_stats.rate_hz < 55

    def check_nothing(seq, clean) -> None:
        assert len(seq) == len(clean)

    return {
        "duplicate_imu_row": (dup_imu, "1 row(s) with duplicate or near-duplicate timestamps", check_dup_imu),
        "near_duplicate_imu_row": (near_dup_imu, "near-duplicate timestamps (< 1 ms apart) dropped", check_dup_imu),
        "duplicate_cam_row": (dup_cam, "1 row(s) with duplicate timestamps dropped (cam0)", check_dup_cam),
        "cam1_missing_frames": (drop_cam1_row, "2 only in cam0", check_unpaired),
        "file_name_not_matching_stamp": (rename_image, "does not match its timestamp", check_renamed),
        "dropped_frames": (drop_frames, "1 dropped-frame gap(s)", check_dropped),
        "imu_gap": (imu_gap, "1 IMU gap(s)", check_gap),
        "imu_rate_50_hz": (imu_50hz, "below 100 Hz", check_50hz),
        "gyro_in_deg_s": (gyro_deg, "gyro values look like deg/s", check_nothing),
    }


WARN_CASES = _warn_cases()


@pytest.mark.parametrize("name", sorted(WARN_CASES))
def test_tolerated_problems_open_with_a_warning(name: str, tiny_euroc: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    corrupt, fragment, check = WARN_CASES[name]
    clean = open_euroc(tiny_euroc)
    assert clean.warnings == []
    corrupt(tiny_euroc)
    seq = open_euroc(tiny_euroc)
    assert any(fragment in w for w in seq.warnings), seq.warnings
    check(seq, clean)
    rc, out, errors = _cli(["info", str(tiny_euroc)], capsys)
    assert rc == 0 and errors == []
    assert fragment in out


def test_duplicate_imu_rows_never_reach_the_estimator_as_zero_steps(tiny_euroc: Path) -> None:
    WARN_CASES["duplicate_imu_row"][0](tiny_euroc)
    seq = open_euroc(tiny_euroc)
    assert np.all(np.diff(seq.imu.t_ns) > 0)
    batches = [b for _, b in seq.frames_with_imu() if b is not None]
    assert all(np.all(np.diff(b.t_ns) > 0) for b in batches)


def test_a_crlf_copy_parses_identically(tiny_euroc: Path) -> None:
    clean = open_euroc(tiny_euroc)
    for rel in ("cam0/data.csv", "cam1/data.csv", "imu0/data.csv", "cam0/sensor.yaml", "cam1/sensor.yaml", "imu0/sensor.yaml"):
        p = _mav(tiny_euroc) / rel
        p.write_bytes(p.read_bytes().replace(b"\n", b"\r\n"))
        assert b"\r\n" in p.read_bytes()
    crlf = open_euroc(tiny_euroc)
    assert crlf.warnings == []
    np.testing.assert_array_equal(crlf.frame_t_ns, clean.frame_t_ns)
    np.testing.assert_array_equal(crlf.imu.t_ns, clean.imu.t_ns)
    np.testing.assert_array_equal(crlf.imu.acc_m_s2, clean.imu.acc_m_s2)
    np.testing.assert_array_equal(crlf.imu.gyro_rad_s, clean.imu.gyro_rad_s)
    np.testing.assert_array_equal(crlf.cam_rows[0], clean.cam_rows[0])
    assert crlf.cam_files == clean.cam_files
    assert crlf.rig.right.distortion == clean.rig.right.distortion
    np.testing.assert_array_equal(crlf.frame(3).right, clean.frame(3).right)


def test_whitespace_and_extra_header_lines_parse_like_euroc(tiny_euroc: Path) -> None:
    clean = open_euroc(tiny_euroc)
    p = _mav(tiny_euroc) / "imu0" / "data.csv"
    lines = _lines(p)
    body = ["# exported by some tool\n", lines[0]] + [
        "  " + ", ".join(ln.strip().split(",")) + "  \n" if not ln.startswith("#") else ln for ln in lines[1:]
    ]
    p.write_text("".join(body))
    seq = open_euroc(tiny_euroc)
    np.testing.assert_array_equal(seq.imu.acc_m_s2, clean.imu.acc_m_s2)
    np.testing.assert_array_equal(seq.imu.t_ns, clean.imu.t_ns)
