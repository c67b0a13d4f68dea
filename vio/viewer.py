"""A Rerun recording of a run: images with their tracks, the map, the trajectory against ground truth.

One :class:`RerunLog` serves both ``vio run --viz`` (fed frame by frame while the
pipeline runs) and ``vio view RUN_DIR`` (fed from a finished run folder). Entities:

* ``world/estimate``, ``world/ground_truth``: line strips of body positions in the
  estimate's world frame W [m] (ground truth brought into W by an SE3 alignment);
* ``world/landmarks``, ``world/keyframes``: points in W [m]; ``world/loops``: one line
  per accepted loop between the two keyframe positions;
* ``world/body``: the body pose T_W_B over time; ``world/body/cam0``: the rectified
  left camera (T_B_C0 and its pinhole), with ``image`` and ``image/tracks``
  (green: stereo-matched, orange: left only) under it;
* ``status/*``: per-frame scalars (tracks, stereo matches, keyframe flag) and
  ``events`` text (loops, resets, warnings).

The timeline ``time`` carries the data timestamps; ``frame`` the frame index.
``rerun`` is imported lazily (extra ``viewer``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vio.errors import VioError
from vio.types import FrameObservations, RectifiedStereoCamera, Trajectory


def _rerun():
    try:
        import rerun as rr
    except ImportError as err:
        raise VioError("the viewer needs the rerun SDK: pip install 'vio[viewer]'") from err
    return rr


@dataclass(frozen=True)
class FrameView:
    """What the viewer shows of one frame.

    Attributes:
        index: frame index; t_ns: timestamp [ns].
        T_W_B: (4, 4) body pose in W, or None while the estimator initialises.
        obs: the frontend's observations (rectified pixels).
        image: (H, W) uint8 rectified left image the pixels refer to, or None (not shown).
        status: a short health word (``ok``, ``initialising``, ``lost``, ...).
    """

    index: int
    t_ns: int
    T_W_B: np.ndarray | None
    obs: FrameObservations | None
    image: np.ndarray | None = None
    status: str = "ok"


class RerunLog:
    """Writes (or streams) one recording. ``dest``: a ``.rrd`` path, ``spawn`` (start a viewer) or a
    ``rerun+http://`` address of a running viewer."""

    def __init__(self, dest: str | Path, camera: RectifiedStereoCamera | None = None, app_id: str = "vio",
                 jpeg_quality: int = 75) -> None:
        rr = _rerun()
        self.jpeg_quality = int(jpeg_quality)
        self._rr = rr
        self.rec = rr.RecordingStream(app_id)
        dest = str(dest)
        if dest == "spawn":
            self.rec.spawn()
        elif dest.startswith("rerun+http://") or dest.startswith("rerun://"):
            self.rec.connect_grpc(dest)
        else:
            Path(dest).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(dest)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if camera is not None:
            self.camera(camera)

    def camera(self, camera: RectifiedStereoCamera) -> None:
        """The rectified left camera: T_B_C0 and its pinhole (static)."""
        rr = self._rr
        T = np.asarray(camera.T_B_Rl, dtype=np.float64)
        self.rec.log("world/body/cam0", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        self.rec.log("world/body/cam0", rr.Pinhole(focal_length=[camera.fx, camera.fy], principal_point=[camera.cx, camera.cy],
                                                   width=camera.width, height=camera.height,
                                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3),
                     static=True)

    def _time(self, index: int, t_ns: int) -> None:
        self.rec.set_time("frame", sequence=int(index))
        self.rec.set_time("time", timestamp=np.datetime64(int(t_ns), "ns"))

    def frame(self, view: FrameView) -> None:
        """One frame: pose, image with tracks, status scalars."""
        rr = self._rr
        self._time(view.index, view.t_ns)
        if view.T_W_B is not None:
            T = np.asarray(view.T_W_B, dtype=np.float64)
            self.rec.log("world/body", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        obs = view.obs
        if view.image is not None:
            # JPEG keeps a minute of 752x480 frames near 20 MB instead of 400 MB raw.
            self.rec.log("world/body/cam0/image",
                         rr.Image(view.image, color_model="L").compress(jpeg_quality=self.jpeg_quality))
        if obs is not None:
            stereo = np.isfinite(obs.uv_right[:, 0])
            colors = np.where(stereo[:, None], [[40, 200, 80]], [[255, 150, 30]]).astype(np.uint8)
            self.rec.log("world/body/cam0/image/tracks",
                         rr.Points2D(obs.uv_left, colors=colors, radii=2.0, class_ids=obs.track_ids % 65535))
            self.rec.log("status/tracks", rr.Scalars([float(len(obs))]))
            self.rec.log("status/stereo_matches", rr.Scalars([float(np.count_nonzero(stereo))]))
            self.rec.log("status/keyframe", rr.Scalars([1.0 if obs.is_keyframe else 0.0]))
        if view.status != "ok":
            self.event(view.index, view.t_ns, f"frame {view.index}: {view.status}", level="WARN")

    def event(self, index: int, t_ns: int, text: str, level: str = "INFO") -> None:
        """A text event on the timeline (loop, reset, gap)."""
        self._time(index, t_ns)
        self.rec.log("events", self._rr.TextLog(text, level=level))

    def trajectory(self, name: str, traj: Trajectory, color: tuple[int, int, int]) -> None:
        """A whole trajectory as a static line strip in W."""
        if len(traj) >= 2:
            self.rec.log(f"world/{name}", self._rr.LineStrips3D([traj.p_W_X], colors=[color], radii=0.004),
                         static=True)

    def map(self, landmarks_W: np.ndarray, keyframes: Trajectory, loops_W: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Landmarks (M, 3), keyframe positions and loop lines, all in W [m] (static)."""
        rr = self._rr
        if len(landmarks_W):
            self.rec.log("world/landmarks", rr.Points3D(np.asarray(landmarks_W), colors=[[150, 150, 150]], radii=0.01),
                         static=True)
        if len(keyframes):
            self.rec.log("world/keyframes", rr.Points3D(keyframes.p_W_X, colors=[[60, 120, 255]], radii=0.02),
                         static=True)
        if loops_W:
            self.rec.log("world/loops", rr.LineStrips3D([np.stack(ab) for ab in loops_W], colors=[[230, 40, 200]],
                                                        radii=0.006), static=True)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def ground_truth_in_estimate_frame(gt: Trajectory, est: Trajectory) -> Trajectory | None:
    """Ground truth brought into the estimate's world frame by the SE3 alignment of the estimate to it."""
    from vio.eval.config import Alignment, EvalConfig
    from vio.eval.evaluate import evaluate
    from vio.geometry import rigid_inverse

    try:
        res = evaluate(gt, est, EvalConfig(align=Alignment.SE3, rpe=(), segments_m=()))
    except VioError:
        return None
    T_Wgt_W = np.eye(4)  # p_gt = R p_W + t
    T_Wgt_W[:3, :3], T_Wgt_W[:3, 3] = res.alignment.rotation, res.alignment.translation
    return gt.transformed(rigid_inverse(T_Wgt_W))


def read_entities(path: str | Path) -> dict[str, int]:
    """Entity path -> number of logged rows in a recording file (for checks and tests)."""
    _rerun()
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        counts[str(chunk.entity_path)] = counts.get(str(chunk.entity_path), 0) + int(chunk.num_rows)
    return counts


def record_run(run_dir: Path, out: Path, dataset: Path | None = None, every: int = 1, images: bool = True,
               progress=None) -> Path:
    """Write a recording of the finished run in ``run_dir`` to ``out`` (``.rrd``).

    The map, keyframes, loops and trajectories come from the run folder; the images and their
    tracks are recomputed by the frontend from the dataset (``dataset``, default: the path in
    ``stats.json``), with the run's configuration and a zero gyro bias for the rotation prediction,
    so they are the tracks the run saw up to that prediction. ``every``: log every N-th frame's image.
    """
    import json

    from vio.config import load_config
    from vio.datasets.trajectory_io import read_tum
    from vio.errors import DatasetError

    run_dir = Path(run_dir)
    stats_path = run_dir / "stats.json"
    if not (run_dir / "trajectory.txt").is_file() or not stats_path.is_file():
        raise DatasetError(run_dir, "not a run folder (trajectory.txt and stats.json expected)")
    try:
        stats = json.loads(stats_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise DatasetError(stats_path, f"not valid JSON ({err.msg})", row=err.lineno) from None
    est = read_tum(run_dir / "trajectory.txt")
    keyframes = read_tum(run_dir / "keyframes.txt") if (run_dir / "keyframes.txt").is_file() else Trajectory.empty()
    landmarks = _read_ply_points(run_dir / "landmarks.ply")
    loops_W = _loop_lines(stats.get("loop_closures") or [], keyframes)

    seq = None
    dataset = dataset or (Path(stats["dataset"]) if stats.get("dataset") else None)
    if dataset is not None and Path(dataset).exists():
        seq = _open(Path(dataset))
    elif images:
        import logging

        logging.getLogger("vio").warning(f"{run_dir}: dataset {dataset} not found: the recording has no images")
    log = RerunLog(out)
    try:
        gt = getattr(seq, "ground_truth", None) if seq is not None else None
        if gt is not None and len(gt):
            gt_W = ground_truth_in_estimate_frame(gt, est)
            if gt_W is not None:
                log.trajectory("ground_truth", gt_W, (120, 120, 120))
        log.trajectory("estimate", est, (255, 80, 40))
        log.map(landmarks, keyframes, loops_W)
        for loop in stats.get("loop_closures") or []:
            if loop.get("query_t_ns") is not None:
                log.event(0, int(loop["query_t_ns"]), f"loop closure: keyframe {loop.get('query_kf')} -> "
                          f"{loop.get('match_kf')}, {loop.get('inliers')} inliers")
        if seq is not None and images:
            _replay_frames(log, seq, est, load_config(run_dir / "config.yaml" if (run_dir / "config.yaml").is_file()
                                                      else None), stats, every, progress)
    finally:
        log.close()
    return Path(out)


def _open(dataset: Path):
    """The run's dataset through the readers' one entry point (an ASL folder, or a bag with detected topics and
    its CameraInfo calibration)."""
    from vio.datasets.open import open_dataset

    return open_dataset(dataset)


def _replay_frames(log: RerunLog, seq, est: Trajectory, cfg, stats: dict, every: int, progress) -> None:
    """Re-track the run's frames and log each one with its pose from the run's trajectory."""
    from vio.frontend.tracker import StereoTracker
    from vio.geometry import integrate_gyro

    tracker = StereoTracker(seq.rig, cfg.frontend)
    log.camera(tracker.camera)
    start_s, seconds = float(stats.get("start_s") or 0.0), stats.get("seconds")
    pose_at = {int(t): i for i, t in enumerate(est.t_ns)}
    T_all = est.matrices()
    zero_bias = np.zeros(3)
    for frame, imu in seq.frames_with_imu(start_s, seconds):
        R_pred = None if imu is None else integrate_gyro(imu, zero_bias)
        obs = tracker.track(frame, R_pred)
        i = pose_at.get(int(frame.t_ns))
        image = None
        if frame.index % max(every, 1) == 0:
            image = obs.image_left if obs.image_left is not None else tracker.rectify_left(frame.left)
        log.frame(FrameView(frame.index, frame.t_ns, None if i is None else T_all[i], obs, image,
                            "ok" if i is not None else "no pose"))
        if progress is not None:
            progress(frame.index)


def _read_ply_points(path: Path) -> np.ndarray:
    """(M, 3) vertices of an ASCII PLY point cloud [m] (empty if the file is missing)."""
    if not path.is_file():
        return np.zeros((0, 3))
    lines = path.read_text(encoding="utf-8").splitlines()
    try:
        end = lines.index("end_header")
    except ValueError:
        from vio.errors import DatasetError

        raise DatasetError(path, "not a PLY file (no end_header)") from None
    rows = [ln.split()[:3] for ln in lines[end + 1:] if ln.strip()]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def _loop_lines(loops: list[dict], keyframes: Trajectory) -> list[tuple[np.ndarray, np.ndarray]]:
    """Start and end positions in W of each accepted loop, looked up among the keyframes by time."""
    if not len(keyframes):
        return []
    out = []
    for loop in loops:
        ta, tb = loop.get("query_t_ns"), loop.get("match_t_ns")
        if ta is None or tb is None:
            continue
        ia = int(np.argmin(np.abs(keyframes.t_ns - int(ta))))
        ib = int(np.argmin(np.abs(keyframes.t_ns - int(tb))))
        out.append((keyframes.p_W_X[ia], keyframes.p_W_X[ib]))
    return out


class LiveViewer:
    """Feeds a :class:`RerunLog` from the pipeline's progress reports while ``vio run --viz`` runs."""

    def __init__(self, dest: str | Path, rig=None) -> None:
        """``rig``: the dataset's :class:`vio.types.StereoRig`, to rectify the left images the frontend
        did not rectify itself (None: only those are shown)."""
        self.log = RerunLog(dest)
        self._rectifier = None
        if rig is not None:
            from vio.frontend.rectify import Rectifier

            self._rectifier = Rectifier(rig)
            self.log.camera(self._rectifier.camera)

    def on_progress(self, p) -> None:
        """One :class:`vio.pipeline.Progress` report."""
        obs = p.obs
        if obs is None:
            return
        est = p.estimate
        image = obs.image_left
        if image is None and self._rectifier is not None and p.frame is not None:
            image = self._rectifier.remap(p.frame.left, 0)
        self.log.frame(FrameView(p.done - 1, obs.t_ns, None if est is None else est.T_W_B, obs, image,
                                 "initialising" if est is None else obs.status.value))

    def finish(self, result) -> None:
        """The final trajectory, keyframes, landmarks and loops of a :class:`vio.types.RunResult`."""
        kf = result.keyframes
        kf_traj = (Trajectory.from_matrices(np.array([k.t_ns for k in kf], np.int64), np.stack([k.T_W_B for k in kf]))
                   if kf else Trajectory.empty())
        self.log.trajectory("estimate", result.trajectory, (255, 80, 40))
        loops = [loop for loop in result.stats.get("loop_closures") or []]
        self.log.map(result.landmarks_W, kf_traj, _loop_lines(loops, kf_traj))

    def close(self) -> None:
        self.log.close()
