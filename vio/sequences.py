"""Named input sequences shared by ``vio demo``, ``vio bench`` and the benchmarks.

Generated sequences are cached under ``$XDG_CACHE_HOME/vio`` (or ``~/.cache/vio``),
keyed by kind, length, seed and generator version, so a second use skips the rendering.
The real EuRoC head and reference trajectories come from the shared data folder.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


def cache_dir() -> Path:
    """Where generated sequences are cached."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "vio"


def synth_cached(seconds: float, seed: int, refresh: bool = False, loop: bool = False,
                 trajectory_tum: Path | None = None, imu_csv: Path | None = None, quiet: bool = False) -> Path:
    """Path of a generated sequence, rendering it only if it is not cached yet.

    Args:
        seconds: length [s]; seed: generator seed; loop: closed path revisiting its start.
        trajectory_tum, imu_csv: semi-real mode (render along this TUM ground truth, copy this IMU csv).
        refresh: regenerate even if cached; quiet: no progress bar.
    """
    from vio.datasets.synthetic import GENERATOR_VERSION, SynthConfig, generate
    from vio.progress import progress_bar

    kind = "semireal" if trajectory_tum is not None else ("loop" if loop else "synth")
    folder = cache_dir() / f"{kind}-{seconds:g}s-seed{seed}-gen{GENERATOR_VERSION}"
    if (folder / "mav0" / "cam0" / "data.csv").is_file() and not refresh:
        print(f"using cached sequence {folder}")
        return folder
    cfg = SynthConfig(seconds=seconds, seed=seed, loop=loop,
                      trajectory_tum=None if trajectory_tum is None else str(trajectory_tum),
                      imu_csv=None if imu_csv is None else str(imu_csv))
    with progress_bar(f"vio synth {folder.name}", quiet=quiet) as bar:
        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        generate(folder, cfg, progress=progress)
    print(f"generated {folder}")
    return folder


def find_shared(explicit: Path | None) -> Path:
    """The folder holding ``euroc_v101_head`` and ``reference_trajectories``.

    ``explicit`` wins; otherwise ``shared/data`` is looked for above this package and above
    the working directory.
    """
    from vio.errors import VioError

    candidates = [explicit] if explicit else []
    here = Path(__file__).resolve()
    candidates += [p / "shared" / "data" for p in list(here.parents) + list(Path.cwd().resolve().parents) + [Path.cwd()]]
    for c in candidates:
        if c is not None and (c / "euroc_v101_head").is_dir():
            return c
    raise VioError("shared data folder not found (pass --shared DIR holding euroc_v101_head/)")


@dataclass(frozen=True)
class BenchSequence:
    """A named benchmark sequence.

    Attributes:
        name: the name on the command line.
        seconds: synthetic length [s] (semi-real: span from the start of the ground truth).
        seed: generator seed.
        loop: closed path revisiting its start.
        semi_real: render along the real V1_01 ground truth with the real V1_01 IMU.
        real_head: the real shared EuRoC head (no rendering).
    """

    name: str
    seconds: float = 60.0
    seed: int = 0
    loop: bool = False
    semi_real: bool = False
    real_head: bool = False


SEQUENCES: dict[str, BenchSequence] = {s.name: s for s in (
    BenchSequence("synth-30", seconds=30.0),
    BenchSequence("synth-60", seconds=60.0),
    BenchSequence("synth-60-seed1", seconds=60.0, seed=1),
    BenchSequence("loop-90", seconds=90.0, loop=True),
    BenchSequence("semireal-v101-30", seconds=30.0, semi_real=True),
    BenchSequence("semireal-v101-60", seconds=60.0, semi_real=True),
    BenchSequence("semireal-v101-full", seconds=1000.0, semi_real=True),
    BenchSequence("real-head", real_head=True),
    BenchSequence("soak-10min", seconds=600.0, loop=True),   # long runs: flat memory, constant time per frame
    BenchSequence("soak-30min", seconds=1800.0, loop=True),
)}
DEFAULT_BENCH = ("synth-60", "semireal-v101-60")


def v101_paths(shared: Path) -> tuple[Path, Path]:
    """(V1_01 ground truth TUM, V1_01 head IMU csv) inside the shared data folder."""
    return (shared / "reference_trajectories" / "V1_01_groundtruth_tum.txt",
            shared / "euroc_v101_head" / "mav0" / "imu0" / "data.csv")


def bench_dataset(seq: BenchSequence, shared: Path) -> tuple[Path, Path | None]:
    """(EuRoC folder, ground-truth TUM overriding the folder's, or None) of a benchmark sequence."""
    v101_gt, v101_imu = v101_paths(shared)
    if seq.real_head:
        return shared / "euroc_v101_head", v101_gt
    if seq.semi_real:
        return synth_cached(seq.seconds, seq.seed, trajectory_tum=v101_gt, imu_csv=v101_imu), None
    return synth_cached(seq.seconds, seq.seed, loop=seq.loop), None


def open_named(name: str, shared: Path | None = None):
    """A ``vio bench`` sequence name (generated and cached on first use) or an ASL folder ->
    (folder, opened :class:`vio.datasets.euroc.EurocSequence`, ground-truth Trajectory or None)."""
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import read_tum

    if name in SEQUENCES:
        dataset, gt_path = bench_dataset(SEQUENCES[name], find_shared(shared))
    else:
        dataset, gt_path = Path(name), None
    seq = open_euroc(dataset)
    return Path(dataset), seq, (read_tum(gt_path) if gt_path else seq.ground_truth)
