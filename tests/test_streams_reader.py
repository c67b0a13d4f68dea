"""Real IMU streams at the reader: out-of-order rows, no imu0, an IMU that starts late, gaps never interpolated."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from vio.cli import main
from vio.datasets.euroc import IMU_MAX_REORDER_NS, open_euroc
from vio.errors import DatasetError


def _imu_csv(root: Path) -> Path:
    return root / "mav0" / "imu0" / "data.csv"


def _edit_rows(root: Path, fn) -> None:
    """Apply ``fn(rows) -> rows`` to the data rows of imu0/data.csv (header kept)."""
    p = _imu_csv(root)
    lines = p.read_text().splitlines(keepends=True)
    head = [ln for ln in lines if ln.startswith("#")]
    rows = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
    p.write_text("".join(head + fn(rows)))


def _stamp(row: str) -> int:
    return int(row.split(",", 1)[0])


def test_imu_rows_slightly_out_of_order_are_sorted_with_a_warning(tiny_euroc: Path) -> None:
    clean = open_euroc(tiny_euroc)

    def swap(rows: list[str]) -> list[str]:
        rows[80], rows[81] = rows[81], rows[80]
        return rows

    _edit_rows(tiny_euroc, swap)
    seq = open_euroc(tiny_euroc)
    assert any("out of time order" in w and "sorted" in w for w in seq.warnings), seq.warnings
    np.testing.assert_array_equal(seq.imu.t_ns, clean.imu.t_ns)
    np.testing.assert_array_equal(seq.imu.acc_m_s2, clean.imu.acc_m_s2)


def test_imu_rows_far_out_of_order_are_an_error_naming_the_row(tiny_euroc: Path) -> None:
    def move_back(rows: list[str]) -> list[str]:
        rows[80], rows[100] = rows[100], rows[80]  # 20 steps of 5 ms: 100 ms back
        return rows

    _edit_rows(tiny_euroc, move_back)
    rows = [ln for ln in _imu_csv(tiny_euroc).read_text().splitlines() if ln and not ln.startswith("#")]
    assert _stamp(rows[80]) - _stamp(rows[81]) > IMU_MAX_REORDER_NS  # the edit took effect
    with pytest.raises(DatasetError, match="decreasing timestamps"):
        open_euroc(tiny_euroc)


def test_a_folder_without_imu0_opens_as_a_sequence_without_imu(tiny_euroc: Path, capsys) -> None:
    shutil.rmtree(tiny_euroc / "mav0" / "imu0")
    seq = open_euroc(tiny_euroc)
    assert not seq.has_imu and seq.imu_noise is None and seq.imu_stats is None
    assert any("no IMU, the estimator runs stereo-only" in w for w in seq.warnings)
    assert all(batch is None for _, batch in seq.frames_with_imu())
    assert main(["info", str(tiny_euroc)]) == 0
    assert "imu          none" in capsys.readouterr().out


def test_an_imu_that_starts_late_is_a_warning_and_early_frames_get_no_invented_samples(tiny_euroc: Path) -> None:
    t = open_euroc(tiny_euroc).frame_t_ns
    start = int(t[3]) + 2_000_000  # the first IMU row 2 ms after frame 3
    _edit_rows(tiny_euroc, lambda rows: [r for r in rows if _stamp(r) >= start])
    seq = open_euroc(tiny_euroc)
    assert any("starts" in w and "after the first frame" in w for w in seq.warnings), seq.warnings
    batches = [b for _, b in seq.frames_with_imu()]
    assert batches[1] is None and batches[2] is None and batches[3] is None
    assert batches[4] is not None and batches[4].t_ns[0] >= start  # not interpolated back to frame 3


def test_an_imu_gap_is_never_interpolated_across(tiny_euroc: Path) -> None:
    t = open_euroc(tiny_euroc).frame_t_ns
    lo, hi = int(t[4]) + 3_000_000, int(t[6]) - 3_000_000  # a gap around frame 5
    _edit_rows(tiny_euroc, lambda rows: [r for r in rows if not lo <= _stamp(r) <= hi])
    seq = open_euroc(tiny_euroc)
    assert len(seq.imu_stats.gaps) == 1
    batches = [b for _, b in seq.frames_with_imu()]
    assert batches[5] is None
    assert batches[4].t_ns[-1] < lo and batches[6].t_ns[0] > hi  # only real samples next to the gap
    assert batches[7].t_ns[0] == t[6] and batches[7].t_ns[-1] == t[7]  # whole intervals as before
    assert batches[2].t_ns[0] == t[1] and batches[2].t_ns[-1] == t[2]


def test_an_imu_without_any_overlap_is_still_an_error(tiny_euroc: Path) -> None:
    t = open_euroc(tiny_euroc).frame_t_ns
    _edit_rows(tiny_euroc, lambda rows: [r for r in rows if _stamp(r) > int(t[-1])])
    with pytest.raises(DatasetError, match="does not cover the image time span at all"):
        open_euroc(tiny_euroc)
