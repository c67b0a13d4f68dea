"""Run the pipeline over one EuRoC-format folder and write its run folder (the library side of ``vio run``)."""

from __future__ import annotations

import io
import logging
import sys
from pathlib import Path


def run_dataset(dataset: Path, out: Path, config_path: Path | None = None, start_s: float = 0.0,
                seconds: float | None = None, show_progress: bool = True, loop_closure: bool | None = None,
                viz: str | None = None, bag_options: dict | None = None, map_options: "MapOptions | None" = None,
                use_imu: bool | None = None, time_offset_s: float | None = None, threads: int | None = None,
                dense: bool = False) -> Path:
    """Open ``dataset``, run the pipeline, write ``out`` atomically; returns ``out``.

    ``start_s`` / ``seconds`` select the span [s from the first frame]; ``loop_closure``
    overrides ``loop.enabled`` of the configuration (None: keep it); ``viz``: stream the run to a
    Rerun recording (a ``.rrd`` path, ``spawn`` or a viewer address; None: no viewer, no cost).
    ``bag_options``: topics and calibration of a ROS bag (see :func:`vio.datasets.open.open_dataset`).
    ``map_options``: localise in a saved map / extend it (:class:`vio.maprun.MapOptions`).
    ``use_imu``: False runs stereo-only (overrides ``backend.use_imu``; None: keep it).
    ``threads``: CPU threads (overrides ``threads``; None: keep it).
    ``dense``: also build the dense map of the run into ``out/dense`` (``vio map``, config section ``dense``).
    ``time_offset_s``: camera-IMU offset ``t_d`` to start from (``t_imu = t_cam + t_d``; see :func:`with_time_offset`).
    """
    from dataclasses import replace

    from vio import __version__
    from vio.config import dump_config, load_config
    from vio.datasets.open import open_dataset
    from vio.errors import EstimatorError
    from vio.fsutil import atomic_output_dir
    from vio.health import WarningCollector, verdict
    from vio.maprun import MapOptions, finish_map, open_prior_map
    from vio.pipeline import Pipeline, Progress
    from vio.progress import progress_bar
    from vio.runio import write_run

    config = load_config(config_path)
    if loop_closure is not None:
        config = replace(config, loop=replace(config.loop, enabled=loop_closure))
    if use_imu is not None:
        config = replace(config, backend=replace(config.backend, use_imu=use_imu))
    if threads is not None:
        config = replace(config, threads=threads)
    mopts = map_options or MapOptions()
    prior_map, map_dir = open_prior_map(mopts, config.loop.enabled)  # a bad map fails before any frame
    seq = open_dataset(dataset, **(bag_options or {}))  # ASL folder or ROS bag
    config = with_time_offset(config, time_offset_s, getattr(seq, "timeshift_cam_imu_s", None))
    # run.log keeps INFO and above whatever the console shows (-q only quietens the console).
    log_buffer = io.StringIO()
    handler = logging.StreamHandler(log_buffer)
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root_logger = logging.getLogger()
    root_level = root_logger.level
    root_logger.setLevel(min(root_level or logging.INFO, logging.INFO))
    root_logger.addHandler(handler)
    collector = WarningCollector()
    logging.getLogger("vio").addHandler(collector)
    for w in seq.warnings:
        logging.getLogger("vio").warning(w)
    bar = progress_bar(f"vio run {seq.name}", total=len(seq.index_range(start_s, seconds)), quiet=not show_progress)

    live = None
    if viz is not None:
        from vio.viewer import LiveViewer

        live = LiveViewer(viz, seq.rig)

    def on_progress(p: Progress) -> None:
        bar.update(1)
        if live is not None:
            live.on_progress(p)
        if p.estimate is not None and p.done % 10 == 0:
            x, y, z = p.estimate.T_W_B[:3, 3]
            bar.set_postfix_str(f"tracks {p.tracks:3d}  p_W_B [{x:+.2f} {y:+.2f} {z:+.2f}] m")
        elif p.estimate is None:
            bar.set_postfix_str("initialising")

    try:
        result = Pipeline(config, prior_map, map_dir or "map", mopts.update).run(
            seq, start_s=start_s, seconds=seconds, progress=on_progress)
        result = finish_map(result, mopts, {"dataset": str(Path(dataset).resolve()), "start_s": start_s,
                                            "seconds": seconds, "vio_version": __version__})
        if live is not None:
            live.finish(result)
    finally:
        bar.close()
        root_logger.removeHandler(handler)
        root_logger.setLevel(root_level)
        logging.getLogger("vio").removeHandler(collector)
        if live is not None:
            live.close()
    extra = {
        "dataset": str(Path(dataset).resolve()),
        "start_s": start_s,
        "seconds": seconds,
        "vio_version": __version__,
    }
    judged = verdict(result.health, collector.records, config.health) if result.health is not None else None
    t0 = int(seq.frame_t_ns[0]) if len(seq.frame_t_ns) else 0
    extra["warnings"] = [w | {"t_s": None if w["t_ns"] is None else (w["t_ns"] - t0) * 1e-9}
                         for w in collector.records]
    if judged is not None:
        extra["health"] = {"status": judged.status, "reasons": list(judged.reasons)}
    with atomic_output_dir(out) as tmp:
        write_run(tmp, result, dump_config(config), log_buffer.getvalue(), extra)
    s = result.stats
    print(f"{s['frames']} frames, {s['keyframes']} keyframes in {s['wall_time_s']:.1f} s "
          f"({s['frames_per_s']:.1f} frames/s, real-time factor {s['real_time_factor']:.2f}), "
          f"peak RSS {s['peak_rss_mb']:.0f} MiB")
    if judged is not None and judged.status == "untrusted":
        raise EstimatorError(f"{out}: the trajectory cannot be trusted: {'; '.join(judged.reasons)} "
                             f"(frames.csv and run.log in the run folder say where)")
    if judged is not None and judged.status == "degraded":
        # A degraded result is never silent: this line goes to stderr even with -q.
        print(f"vio run: degraded: {'; '.join(judged.reasons)}", file=sys.stderr)
    if dense:
        _dense_map(Path(out), Path(dataset), config.dense, show_progress, result.trajectory)
    return Path(out)


def _dense_map(run_dir: Path, dataset: Path, cfg, show_progress: bool, trajectory) -> None:
    """The dense map of a finished run folder (``vio run --dense``), written atomically into ``run_dir/dense``."""
    from vio.dense import build_dense_map, write_dense_map
    from vio.progress import progress_bar

    bar = progress_bar(f"vio map {run_dir.name}", unit="keyframe", quiet=not show_progress)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        result = build_dense_map(run_dir, dataset, cfg, progress)
    finally:
        bar.close()
    out = write_dense_map(run_dir / "dense", result, trajectory)
    print(f"dense map written to {out}")


def with_time_offset(config: "VioConfig", time_offset_s: float | None,
                     kalibr_shift_s: tuple[float, float] | None) -> "VioConfig":
    """``config`` with ``backend.time_offset.initial_s`` [s] (Kalibr's sign, ``t_imu = t_cam + t_d``) set from
    ``--time-offset`` when given, else from a Kalibr camchain's cam0 ``timeshift_cam_imu`` when the
    configuration leaves it at 0."""
    from dataclasses import replace

    shift = time_offset_s
    if shift is None and kalibr_shift_s is not None and config.backend.time_offset.initial_s == 0.0:
        shift = float(kalibr_shift_s[0])
    if shift is None:
        return config
    b = config.backend
    return replace(config, backend=replace(b, time_offset=replace(b.time_offset, initial_s=float(shift))))
