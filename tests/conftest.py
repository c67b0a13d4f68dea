"""Shared fixtures: the real data folder and a small, writable EuRoC copy.

``shared/`` sits beside the repository (CI clones the repo into a folder whose
parent also holds ``shared/``), so it is found relative to this file.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"

TINY_FRAMES = 10  # stereo frames kept in tiny_euroc
TINY_IMU_MARGIN_NS = 500_000_000  # IMU kept after the last frame [ns]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to the read-only shared test data (``../shared/data``)."""
    if not SHARED.is_dir():
        pytest.skip(f"shared test data not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def v101_head(shared_data: Path) -> Path:
    """The real EuRoC V1_01 head (40 stereo frames, whole-flight IMU), read-only."""
    return shared_data / "euroc_v101_head"


def make_tiny_euroc(src: Path, dst: Path, frames: int = TINY_FRAMES, imu_margin_ns: int = TINY_IMU_MARGIN_NS) -> Path:
    """Copy the first ``frames`` stereo frames of EuRoC folder ``src`` into ``dst`` (+ the IMU covering them).

    The data.csv files keep their headers and byte layout; the IMU keeps the
    rows up to ``imu_margin_ns`` after the last frame. Returns ``dst``.
    """
    smav, dmav = src / "mav0", dst / "mav0"
    dmav.mkdir(parents=True)
    last_t = 0
    for cam in ("cam0", "cam1"):
        (dmav / cam / "data").mkdir(parents=True)
        shutil.copyfile(smav / cam / "sensor.yaml", dmav / cam / "sensor.yaml")
        lines = (smav / cam / "data.csv").read_text().splitlines(keepends=True)
        header = [ln for ln in lines if ln.startswith("#")]
        rows = [ln for ln in lines if ln.strip() and not ln.startswith("#")][:frames]
        (dmav / cam / "data.csv").write_text("".join(header + rows))
        for row in rows:
            t, name = (s.strip() for s in row.split(","))
            shutil.copyfile(smav / cam / "data" / name, dmav / cam / "data" / name)
            last_t = max(last_t, int(t))
    (dmav / "imu0").mkdir()
    shutil.copyfile(smav / "imu0" / "sensor.yaml", dmav / "imu0" / "sensor.yaml")
    out = []
    with open(smav / "imu0" / "data.csv") as fh:
        for line in fh:
            if line.startswith("#"):
                out.append(line)
                continue
            if int(line.split(",", 1)[0]) > last_t + imu_margin_ns:
                break
            out.append(line)
    (dmav / "imu0" / "data.csv").write_text("".join(out))
    for extra in ("body.yaml",):
        if (smav / extra).exists():
            shutil.copyfile(smav / extra, dmav / extra)
    return dst


@pytest.fixture
def tiny_euroc(tmp_path: Path, v101_head: Path) -> Path:
    """A writable copy of the real head: 10 stereo frames and ~1 s of IMU (ROOT, containing mav0/)."""
    return make_tiny_euroc(v101_head, tmp_path / "tiny")


@pytest.fixture(scope="session")
def synth_short(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s synthetic EuRoC folder (seed 11, 1 s standstill) shared by the tests that only need some run."""
    from vio.cli import main

    out = tmp_path_factory.mktemp("synth_short") / "seq"
    assert main(["-q", "synth", str(out), "--seconds", "4", "--seed", "11", "--static-start", "1.0"]) == 0
    return out


@pytest.fixture(scope="session")
def synth_short_run(synth_short: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default run folder of :func:`synth_short` (read-only for the tests that share it)."""
    from vio.cli import main

    out = tmp_path_factory.mktemp("synth_short_run") / "run"
    assert main(["-q", "run", str(synth_short), "--out", str(out)]) == 0
    return out


RENDERING_FIXTURES = {"synth_short", "synth_short_run"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests that need a rendered sequence and a pipeline run are ``slow`` (CI runs them; ``-m 'not slow'``
    leaves a fast set for iterating)."""
    for item in items:
        if RENDERING_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
