"""Short commands stay short: what building the parser and a plot-less `vio eval` import.

Every command module is imported to build ``vio``'s parser, so each must keep its
heavy libraries inside ``run()``; a plot-less evaluation needs numpy and scipy
only. Checked in a fresh interpreter through ``sys.modules`` (a property, not a
timing).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REF = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference_trajectories"

#: Libraries that cost a large part of a second or more to import (or need an optional extra).
HEAVY = ("cv2", "gtsam", "matplotlib", "scipy", "pycolmap", "rosbags", "mcap", "ray", "open3d", "rerun", "evo")


def _imported_after(code: str) -> list[str]:
    """Top-level package names of HEAVY that ``code`` leaves in sys.modules, in a fresh interpreter."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    loaded = set(json.loads(out.stdout.strip().splitlines()[-1]))
    return sorted(loaded & set(HEAVY))


def test_building_the_parser_of_every_command_imports_no_heavy_library() -> None:
    assert _imported_after("import vio.cli\nvio.cli.build_parser()") == []


def test_the_probe_sees_a_heavy_import() -> None:
    assert _imported_after("import vio.cli\nimport scipy.spatial") == ["scipy"]


def test_a_known_command_builds_only_its_own_parser() -> None:
    code = "import vio.cli\np = vio.cli._parser_for(['-q', 'eval', '--help'])\nprint(p.prog)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "vio"
    help_text = subprocess.run([sys.executable, "-m", "vio", "--help"], capture_output=True, text=True, check=True)
    assert "eval" in help_text.stdout and "synth" in help_text.stdout  # help still lists every command


@pytest.mark.skipif(not (REF / "V1_01_groundtruth_tum.txt").is_file(), reason="shared reference trajectories absent")
def test_a_plot_less_eval_imports_neither_matplotlib_nor_sensor_libraries(tmp_path: Path) -> None:
    argv = ["-q", "eval", "--gt", str(REF / "V1_01_groundtruth_tum.txt"), "--est", str(REF / "V1_01_openvins_tum.txt"),
            "--no-plots", "--out", str(tmp_path / "rep")]
    loaded = _imported_after(f"import vio.cli\nassert vio.cli.main({argv!r}) == 0")
    assert (tmp_path / "rep" / "report.json").is_file()
    assert loaded == ["scipy"]  # rotations; matplotlib, OpenCV, GTSAM, pycolmap stay out
