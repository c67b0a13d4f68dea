"""``vio info``: a JSON-able summary of an opened EuRoC sequence and its text rendering.

Units: seconds [s] for durations and offsets, Hz for rates, metres for
positions (camera positions are in the body = IMU frame), pixels for
intrinsics, continuous-time IMU noise densities as in sensor.yaml.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vio.datasets.euroc import EurocSequence
from vio.datasets.streamcheck import Gap, StreamStats
from vio.datasets.table import ns_to_seconds_str
from vio.types import CameraModel

__all__ = ["summarize", "format_info", "gt_coverage"]

GT_MATCH_MIN_NS = 10_000_000  # a frame "has" ground truth within max(this, 2 x median GT step)


def _gap(g: Gap) -> dict[str, Any]:
    return {"index": g.index, "row": g.row, "t_ns": g.t_ns, "dt_s": g.dt_ns * 1e-9, "offset_s": round(g.offset_s, 6)}


def _stream(s: StreamStats) -> dict[str, Any]:
    return {
        "file": str(s.path),
        "rows": s.rows,
        "kept": s.kept,
        "duplicates_dropped": s.duplicates,
        "first_t_ns": s.t0_ns,
        "last_t_ns": s.t1_ns,
        "duration_s": (s.t1_ns - s.t0_ns) * 1e-9,
        "rate_hz": round(s.rate_hz, 4),
        "nominal_rate_hz": s.nominal_rate_hz,
        "gaps": [_gap(g) for g in s.gaps],
    }


def _camera(cam: CameraModel) -> dict[str, Any]:
    R = cam.T_B_C[:3, :3]
    return {
        "resolution": [cam.width, cam.height],
        "intrinsics": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy},
        "distortion_model": cam.distortion_model.value,
        "distortion": list(cam.distortion),
        "rate_hz": cam.rate_hz,
        "p_B_C_m": [float(v) for v in cam.T_B_C[:3, 3]],
        "optical_axis_in_B": [float(v) for v in R[:, 2]],
        "T_B_C": cam.T_B_C.tolist(),
    }


def gt_coverage(frame_t_ns: np.ndarray, gt_t_ns: np.ndarray) -> dict[str, Any]:
    """Ground-truth coverage of (N,) frame stamps by (M,) sorted GT stamps [ns].

    ``span_pct``: % of the frame span inside the GT span. ``frames_pct``: % of
    frames with a GT stamp within ``tolerance_s`` (max(10 ms, 2 x median GT step)).
    """
    f = np.asarray(frame_t_ns, dtype=np.int64)
    g = np.asarray(gt_t_ns, dtype=np.int64)
    if len(g) == 0 or len(f) == 0:
        return {"span_pct": 0.0, "frames_pct": 0.0, "frames_matched": 0, "tolerance_s": None}
    span = int(f[-1] - f[0])
    overlap = max(0, int(min(f[-1], g[-1]) - max(f[0], g[0])))
    span_pct = 100.0 * overlap / span if span > 0 else (100.0 if g[0] <= f[0] <= g[-1] else 0.0)
    med = float(np.median(np.diff(g))) if len(g) > 1 else 0.0
    tol = int(max(GT_MATCH_MIN_NS, 2 * med))
    j = np.clip(np.searchsorted(g, f), 1, max(1, len(g) - 1))
    d = np.minimum(np.abs(g[j] - f), np.abs(g[j - 1] - f)) if len(g) > 1 else np.abs(g[0] - f)
    matched = int((d <= tol).sum())
    return {
        "span_pct": round(span_pct, 3),
        "frames_pct": round(100.0 * matched / len(f), 3),
        "frames_matched": matched,
        "tolerance_s": tol * 1e-9,
    }


def summarize(seq: EurocSequence) -> dict[str, Any]:
    """JSON-able summary: durations, counts, rates (measured vs nominal), gaps, calibration, GT coverage."""
    t = seq.frame_t_ns
    only0, only1 = seq.unpaired_t_ns
    rig = seq.rig
    n = seq.imu_noise
    imu = None  # no IMU stream: the estimator runs stereo-only
    if seq.imu_stats is not None:
        imu = _stream(seq.imu_stats)
        imu["starts_before_first_frame_s"] = (int(t[0]) - seq.imu_stats.t0_ns) * 1e-9
        imu["ends_after_last_frame_s"] = (seq.imu_stats.t1_ns - int(t[-1])) * 1e-9
    frame_rate = 1e9 / float(np.median(np.diff(t))) if len(t) > 1 else float("nan")
    out: dict[str, Any] = {
        "dataset": str(seq.root),
        "duration_s": seq.duration_s,
        "first_frame_t_s": ns_to_seconds_str(int(t[0])),
        "last_frame_t_s": ns_to_seconds_str(int(t[-1])),
        "frames": {
            "paired": len(t),
            "rate_hz": round(frame_rate, 4) if np.isfinite(frame_rate) else None,
            "nominal_rate_hz": rig.left.rate_hz,
            "cam0": _stream(seq.cam_stats[0]) | {"unpaired": len(only0), "first_unpaired_t_ns": [int(v) for v in only0[:5]]},
            "cam1": _stream(seq.cam_stats[1]) | {"unpaired": len(only1), "first_unpaired_t_ns": [int(v) for v in only1[:5]]},
            "dropped": [_gap(g) for g in seq.frame_gaps],
        },
        "image_size": [rig.left.width, rig.left.height],
        "imu": imu,
        "calibration": {
            "cam0": _camera(rig.left),
            "cam1": _camera(rig.right),
            "baseline_m": rig.baseline_m,
            "p_C0_C1_m": [float(v) for v in rig.T_Cl_Cr[:3, 3]],
            "imu_noise": None if n is None else {
                "gyro_noise_density": n.gyro_noise_density,
                "gyro_random_walk": n.gyro_random_walk,
                "acc_noise_density": n.acc_noise_density,
                "acc_random_walk": n.acc_random_walk,
                "rate_hz": n.rate_hz,
            },
        },
        "ground_truth": None,
        "warnings": list(seq.warnings),
    }
    gt = seq.ground_truth
    if gt is not None:
        out["ground_truth"] = {
            "source": str(seq.ground_truth_source),
            "frame": gt.frame,
            "poses": len(gt),
            "first_t_s": ns_to_seconds_str(int(gt.t_ns[0])) if len(gt) else None,
            "last_t_s": ns_to_seconds_str(int(gt.t_ns[-1])) if len(gt) else None,
            "path_length_m": gt.path_length_m(),
            "coverage": gt_coverage(t, gt.t_ns),
        }
    return out


def _vec(v: list[float], digits: int = 4) -> str:
    return "[" + ", ".join(f"{x:+.{digits}f}" for x in v) + "]"


def _gaps_text(gaps: list[dict[str, Any]], unit: str = "ms") -> str:
    if not gaps:
        return "none"
    shown = ", ".join(f"row {g['row']} at +{g['offset_s']:.3f} s ({g['dt_s'] * 1e3:.1f} {unit})" for g in gaps[:5])
    return f"{len(gaps)}: {shown}" + (", ..." if len(gaps) > 5 else "")


def format_info(summary: dict[str, Any]) -> str:
    """Render :func:`summarize`'s dict as readable multi-line text."""
    s = summary
    fr, imu, cal = s["frames"], s["imu"], s["calibration"]
    lines = [
        f"dataset      {s['dataset']}",
        f"duration     {s['duration_s']:.3f} s of stereo frames ({s['first_frame_t_s']} .. {s['last_frame_t_s']})",
        f"frames       {fr['paired']} stereo pairs at {fr['rate_hz']} Hz (nominal {fr['nominal_rate_hz']:g} Hz)",
    ]
    for cam in ("cam0", "cam1"):
        c = fr[cam]
        lines.append(
            f"  {cam}       {c['rows']} rows, {c['kept']} kept, {c['duplicates_dropped']} duplicates dropped, "
            f"{c['unpaired']} unpaired"
            + (f" (first: {', '.join(map(str, c['first_unpaired_t_ns']))})" if c["unpaired"] else "")
        )
    lines += [
        f"  dropped    {_gaps_text(fr['dropped'])}",
        f"image size   {s['image_size'][0]}x{s['image_size'][1]} px",
    ]
    if imu is None:
        lines.append("imu          none (no imu0 folder: `vio run` is stereo-only)")
    else:
        lines += [
            f"imu          {imu['kept']} samples ({imu['rows']} rows, {imu['duplicates_dropped']} duplicates dropped), "
            f"{imu['duration_s']:.3f} s at {imu['rate_hz']} Hz (nominal {imu['nominal_rate_hz']:g} Hz)",
            f"  span       starts {imu['starts_before_first_frame_s']:.3f} s before the first frame, "
            f"ends {imu['ends_after_last_frame_s']:.3f} s after the last",
            f"  gaps       {_gaps_text(imu['gaps'])}",
        ]
    lines += [
        "calibration",
    ]
    for cam in ("cam0", "cam1"):
        c = cal[cam]
        k = c["intrinsics"]
        lines += [
            f"  {cam}       fx {k['fx']:g}  fy {k['fy']:g}  cx {k['cx']:g}  cy {k['cy']:g} px, "
            f"{c['distortion_model']} {_vec(c['distortion'], 8)}",
            f"             position in body {_vec(c['p_B_C_m'])} m, optical axis in body {_vec(c['optical_axis_in_B'], 3)}",
        ]
    n = cal["imu_noise"]
    lines.append(f"  stereo     baseline {cal['baseline_m']:.4f} m, cam1 in cam0 {_vec(cal['p_C0_C1_m'])} m")
    lines += [] if n is None else [
        f"  imu noise  gyro {n['gyro_noise_density']:.4g} rad/s/sqrt(Hz), gyro walk {n['gyro_random_walk']:.4g} rad/s^2/sqrt(Hz), "
        f"acc {n['acc_noise_density']:.4g} m/s^2/sqrt(Hz), acc walk {n['acc_random_walk']:.4g} m/s^3/sqrt(Hz)",
    ]
    gt = s["ground_truth"]
    if gt is None:
        lines.append("ground truth none (no state_groundtruth_estimate0/data.csv or vicon0/data.csv; use --gt TUM)")
    else:
        cov = gt["coverage"]
        lines += [
            f"ground truth {gt['poses']} poses from {gt['source']} (frame {gt['frame']}), "
            f"{gt['first_t_s']} .. {gt['last_t_s']}, path {gt['path_length_m']:.2f} m",
            f"  coverage   {cov['span_pct']:.1f}% of the frame span, {cov['frames_matched']}/{fr['paired']} frames "
            f"({cov['frames_pct']:.1f}%) within {cov['tolerance_s'] * 1e3:.0f} ms of a pose"
            if cov["tolerance_s"] is not None
            else "  coverage   0%",
        ]
    if s["warnings"]:
        lines.append(f"warnings     {len(s['warnings'])}")
        lines += [f"  - {w}" for w in s["warnings"]]
    else:
        lines.append("warnings     none")
    return "\n".join(lines)
