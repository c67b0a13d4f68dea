"""The saved map (``RUN_DIR/map/``): keyframes with their place-recognition features, pose graph, calibration.

A map folder holds two files:

* ``map.yaml``, the header: ``format`` ("vio-map"), ``version``, ``map_id`` (random, also in the
  arrays, so a header never pairs with another map's arrays), the vio version, the rectified
  stereo camera every pixel and point is expressed in (``fx fy cx cy baseline_m width height
  T_B_Rl``), the SHA-256 of the vocabulary file the bags of words were made with, the counts
  and one entry per session (the runs merged into the map).
* ``map.npz``, uncompressed, no pickles; variable-length rows are concatenated, with offsets:

  ====================  ==================  ==========================================================
  ``kf_t_ns``           (K,) int64          keyframe times [ns]
  ``kf_session``        (K,) int16          session of each keyframe (index into the header's sessions)
  ``kf_T_W_B``          (K, 4, 4) float64   keyframe body poses in the map frame W [m]
  ``feat_start``        (K + 1,) int64      keyframe k's features are rows feat_start[k]:feat_start[k+1]
  ``feat_uv``           (F, 2) float32      rectified left pixels [px]
  ``feat_desc``         (F, 32) uint8       upright ORB descriptors
  ``feat_p_Rl``         (F, 3) float32      stereo points in the keyframe's rectified left camera [m],
                                            NaN without depth
  ``bow_start``         (K + 1,) int64      offsets of the bags of words
  ``bow_words``         (W,) int32          word ids (sorted within a keyframe)
  ``bow_weights``       (W,) float64        TF-IDF weights (L1-normalised per keyframe)
  ``edge_ab``           (E, 2) int32        pose-graph edge between keyframes a and b ...
  ``edge_T_a_b``        (E, 4, 4) float64   ... measuring T_Ba_Bb [m]
  ``edge_cov``          (E, 6, 6) float64   its covariance (GTSAM tangent order rot, trans)
  ``edge_kind``         (E,) uint8          0 odometry, 1 loop within a session, 2 loop across sessions
  ``edge_inlier``       (E,) bool           kept by the robust pose-graph optimisation
  ``map_id``            str                 as in the header
  ====================  ==================  ==========================================================

The landmarks are the keyframes' stereo points (``feat_p_Rl`` of the features with depth, each with
its descriptor): the loop closer's database holds them per keyframe, so that is the landmark set
(world position ``T_W_B @ T_B_Rl @ p_Rl``); there is no separate landmark table.

:func:`load_map` refuses, with one :class:`MapError` line naming the file, a missing or corrupt
file, another format or version, and inconsistent arrays; :meth:`VioMap.check_compatible` refuses
a map made with another calibration or another vocabulary.
"""

from __future__ import annotations

import hashlib
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vio.errors import DatasetError
from vio.types import RectifiedStereoCamera

FORMAT = "vio-map"
VERSION = 1
HEADER = "map.yaml"
ARRAYS = "map.npz"
EDGE_ODOMETRY, EDGE_LOOP, EDGE_MAP_LOOP = 0, 1, 2

# name -> (dtype, trailing shape); the leading dimension is checked against the counts
_SPEC: dict[str, tuple[str, tuple[int, ...]]] = {
    "kf_t_ns": ("int64", ()), "kf_session": ("int16", ()), "kf_T_W_B": ("float64", (4, 4)),
    "feat_start": ("int64", ()), "feat_uv": ("float32", (2,)), "feat_desc": ("uint8", (32,)),
    "feat_p_Rl": ("float32", (3,)), "bow_start": ("int64", ()), "bow_words": ("int32", ()),
    "bow_weights": ("float64", ()), "edge_ab": ("int32", (2,)), "edge_T_a_b": ("float64", (4, 4)),
    "edge_cov": ("float64", (6, 6)), "edge_kind": ("uint8", ()), "edge_inlier": ("bool", ()),
}


class MapError(DatasetError):
    """A map that cannot be used: ``path: reason`` (one line)."""


@dataclass(frozen=True)
class VioMap:
    """A map in memory: the arrays of ``map.npz`` (see the module docstring) plus the header.

    Attributes:
        camera: the rectified stereo camera of the pixels and points.
        vocabulary_sha256: SHA-256 (hex) of the vocabulary file of the bags of words.
        arrays: name -> array, exactly the table of the module docstring.
        sessions: one dict per merged run (dataset, start_s, keyframes, vio_version).
        map_id: random identifier shared by the header and the arrays.
    """

    camera: RectifiedStereoCamera
    vocabulary_sha256: str
    arrays: dict[str, np.ndarray]
    sessions: tuple[dict, ...] = ()
    map_id: str = field(default_factory=lambda: uuid.uuid4().hex)

    @property
    def num_keyframes(self) -> int:
        return len(self.arrays["kf_t_ns"])

    @property
    def T_W_B(self) -> np.ndarray:
        """(K, 4, 4) keyframe body poses in the map frame [m]."""
        return self.arrays["kf_T_W_B"]

    def features(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Keyframe ``k``: (uv (N, 2), desc (N, 32), p_Rl (N, 3), words (M,), weights (M,)) views."""
        a = self.arrays
        f0, f1 = a["feat_start"][k], a["feat_start"][k + 1]
        w0, w1 = a["bow_start"][k], a["bow_start"][k + 1]
        return (a["feat_uv"][f0:f1], a["feat_desc"][f0:f1], a["feat_p_Rl"][f0:f1],
                a["bow_words"][w0:w1], a["bow_weights"][w0:w1])

    def size_bytes(self) -> int:
        """Bytes of the arrays (what ``map.npz`` holds, without the zip headers)."""
        return int(sum(v.nbytes for v in self.arrays.values()))

    def header(self) -> dict[str, Any]:
        """The ``map.yaml`` content."""
        c = self.camera
        return {
            "format": FORMAT, "version": VERSION, "map_id": self.map_id,
            "camera": {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "baseline_m": c.baseline_m,
                       "width": c.width, "height": c.height,
                       "T_B_Rl": np.asarray(c.T_B_Rl, np.float64).tolist()},
            "vocabulary_sha256": self.vocabulary_sha256,
            "keyframes": self.num_keyframes, "features": int(len(self.arrays["feat_uv"])),
            "edges": int(len(self.arrays["edge_kind"])), "sessions": [dict(s) for s in self.sessions],
        }

    def check_compatible(self, camera: RectifiedStereoCamera, vocabulary_sha256: str, path: str | Path) -> None:
        """Raise :class:`MapError` (naming ``path``) unless the map fits this camera and vocabulary."""
        mine = self.camera
        for name in ("fx", "fy", "cx", "cy", "baseline_m", "width", "height"):
            a, b = float(getattr(mine, name)), float(getattr(camera, name))
            if abs(a - b) > 1e-6 * max(1.0, abs(b)):
                raise MapError(path, f"made with another calibration ({name} {a:.6g} in the map, {b:.6g} in "
                                     "this dataset's rectified camera)")
        if not np.allclose(mine.T_B_Rl, camera.T_B_Rl, rtol=0, atol=1e-6):
            raise MapError(path, "made with another calibration (camera-body transform T_B_Rl differs)")
        if vocabulary_sha256 != self.vocabulary_sha256:
            raise MapError(path, f"made with another vocabulary (sha256 {self.vocabulary_sha256[:12]} in the map, "
                                 f"{vocabulary_sha256[:12]} now)")

    def equals(self, other: "VioMap") -> bool:
        """Bit-for-bit equality (arrays, dtypes, header)."""
        if self.header() != other.header() or self.arrays.keys() != other.arrays.keys():
            return False
        return all(a.dtype == other.arrays[k].dtype and a.shape == other.arrays[k].shape
                   and a.tobytes() == other.arrays[k].tobytes() for k, a in self.arrays.items())


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes (the identity of a vocabulary)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def empty_arrays() -> dict[str, np.ndarray]:
    """The arrays of a map without keyframes."""
    out = {k: np.zeros((0, *shape), dtype) for k, (dtype, shape) in _SPEC.items()}
    out["feat_start"] = np.zeros(1, np.int64)
    out["bow_start"] = np.zeros(1, np.int64)
    return out


def build_arrays(t_ns: np.ndarray, session: np.ndarray, T_W_B: np.ndarray,
                 features: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                 edges: list[tuple[int, int, np.ndarray, np.ndarray, int, bool]]) -> dict[str, np.ndarray]:
    """Arrays of a map from per-keyframe data.

    Args:
        t_ns: (K,) keyframe times [ns]; session: (K,) session indices; T_W_B: (K, 4, 4) poses [m].
        features: per keyframe (uv (N, 2) [px], desc (N, 32) uint8, p_Rl (N, 3) [m], words (M,), weights (M,)).
        edges: (a, b, T_a_b (4, 4), covariance (6, 6), kind, inlier) per pose-graph edge.
    """
    k = len(t_ns)
    if not (len(session) == len(T_W_B) == len(features) == k):
        raise ValueError("map: per-keyframe inputs differ in length")
    if k == 0:
        arrays = empty_arrays()
    else:
        n_feat = np.array([len(f[0]) for f in features], np.int64)
        n_bow = np.array([len(f[3]) for f in features], np.int64)
        arrays = {
            "kf_t_ns": np.asarray(t_ns, np.int64), "kf_session": np.asarray(session, np.int16),
            "kf_T_W_B": np.asarray(T_W_B, np.float64).reshape(k, 4, 4),
            "feat_start": np.r_[0, np.cumsum(n_feat)].astype(np.int64),
            "feat_uv": np.concatenate([np.asarray(f[0], np.float32).reshape(-1, 2) for f in features]),
            "feat_desc": np.concatenate([np.asarray(f[1], np.uint8).reshape(-1, 32) for f in features]),
            "feat_p_Rl": np.concatenate([np.asarray(f[2], np.float32).reshape(-1, 3) for f in features]),
            "bow_start": np.r_[0, np.cumsum(n_bow)].astype(np.int64),
            "bow_words": np.concatenate([np.asarray(f[3], np.int32) for f in features]),
            "bow_weights": np.concatenate([np.asarray(f[4], np.float64) for f in features]),
        }
    e = len(edges)
    arrays |= {
        "edge_ab": np.array([(a, b) for a, b, *_ in edges], np.int32).reshape(e, 2),
        "edge_T_a_b": np.array([T for _, _, T, *_ in edges], np.float64).reshape(e, 4, 4),
        "edge_cov": np.array([c for *_, c, _, _ in edges], np.float64).reshape(e, 6, 6),
        "edge_kind": np.array([kind for *_, kind, _ in edges], np.uint8),
        "edge_inlier": np.array([inl for *_, inl in edges], bool),
    }
    return {name: np.ascontiguousarray(arrays[name]) for name in _SPEC}


def merge(base: VioMap, new: VioMap, cross_edges: list[tuple[int, int, np.ndarray, np.ndarray, bool]]) -> VioMap:
    """``base`` extended by the keyframes of ``new`` (already in base's map frame, made with a camera
    and vocabulary :meth:`VioMap.check_compatible` accepted).

    ``new``'s keyframe k becomes ``base.num_keyframes + k``, its sessions follow base's.
    ``cross_edges``: (base keyframe, new keyframe, T_base_new (4, 4), covariance (6, 6), inlier)
    loop edges between the two (kind :data:`EDGE_MAP_LOOP`).
    """
    kb = base.num_keyframes
    a, b = base.arrays, new.arrays
    out = {}
    for name in _SPEC:
        x, y = a[name], b[name]
        if name in ("feat_start", "bow_start"):
            out[name] = np.r_[x, y[1:] + x[-1]].astype(np.int64)
        elif name == "kf_session":
            out[name] = np.r_[x, y + len(base.sessions)].astype(np.int16)
        elif name == "edge_ab":
            out[name] = np.concatenate([x, y + kb]).astype(np.int32)
        else:
            out[name] = np.concatenate([x, y])
    n = len(cross_edges)
    cross = {
        "edge_ab": np.array([(i, j + kb) for i, j, *_ in cross_edges], np.int32).reshape(n, 2),
        "edge_T_a_b": np.array([T for _, _, T, _, _ in cross_edges], np.float64).reshape(n, 4, 4),
        "edge_cov": np.array([c for _, _, _, c, _ in cross_edges], np.float64).reshape(n, 6, 6),
        "edge_kind": np.full(n, EDGE_MAP_LOOP, np.uint8),
        "edge_inlier": np.array([inl for *_, inl in cross_edges], bool),
    }
    for name, arr in cross.items():
        out[name] = np.concatenate([out[name], arr])
    return VioMap(base.camera, base.vocabulary_sha256, {k: np.ascontiguousarray(v) for k, v in out.items()},
                  base.sessions + new.sessions)


# ----------------------------------------------------------------------------- files


def save_map(folder: str | Path, m: VioMap) -> Path:
    """Write ``folder/map.yaml`` and ``folder/map.npz`` (the folder is created); returns ``folder``.

    Called inside the run's atomic output folder, so a failed run leaves no half-written map.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(folder / ARRAYS, map_id=np.array(m.map_id), **m.arrays)
    text = "# vio map header; arrays in map.npz (see vio/mapstore.py)\n" + yaml.safe_dump(m.header(), sort_keys=False)
    (folder / HEADER).write_text(text, encoding="utf-8")
    return folder


def map_folder(path: str | Path) -> Path:
    """The map folder of ``path``: a map folder itself or a run folder holding ``map/``."""
    path = Path(path)
    if (path / HEADER).is_file():
        return path
    if (path / "map" / HEADER).is_file():
        return path / "map"
    raise MapError(path, f"no map here (neither {HEADER} nor map/{HEADER}); pass a run folder or its map/ folder")


def load_map(path: str | Path) -> VioMap:
    """Read a map folder (or a run folder holding ``map/``); every problem is one :class:`MapError` line."""
    folder = map_folder(path)
    hpath, apath = folder / HEADER, folder / ARRAYS
    try:
        head = yaml.safe_load(hpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise MapError(hpath, f"unreadable map header ({type(err).__name__})") from None
    if not isinstance(head, dict) or head.get("format") != FORMAT:
        raise MapError(hpath, f"not a vio map header (format {head.get('format') if isinstance(head, dict) else None!r})")
    if head.get("version") != VERSION:
        raise MapError(hpath, f"map format version {head.get('version')!r}, this build reads version {VERSION}")
    try:
        cam = head["camera"]
        camera = RectifiedStereoCamera(fx=float(cam["fx"]), fy=float(cam["fy"]), cx=float(cam["cx"]),
                                       cy=float(cam["cy"]), baseline_m=float(cam["baseline_m"]),
                                       T_B_Rl=np.array(cam["T_B_Rl"], np.float64), width=int(cam["width"]),
                                       height=int(cam["height"]))
        voc = str(head["vocabulary_sha256"])
        sessions = tuple(dict(s) for s in head.get("sessions") or ())
        map_id = str(head["map_id"])
        counts = (int(head["keyframes"]), int(head["features"]), int(head["edges"]))
    except (KeyError, TypeError, ValueError) as err:
        raise MapError(hpath, f"map header lacks or garbles a field ({type(err).__name__}: {err})") from None
    if not apath.is_file():
        raise MapError(apath, "map arrays file missing")
    try:
        with np.load(apath, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as err:
        raise MapError(apath, f"corrupt map arrays ({type(err).__name__}: {err})") from None
    if str(data.pop("map_id", "")) != map_id:
        raise MapError(apath, f"belongs to another map than {hpath.name} (map_id differs)")
    arrays = _checked(apath, data, counts)
    return VioMap(camera, voc, arrays, sessions, map_id)


def _checked(apath: Path, data: dict[str, np.ndarray], counts: tuple[int, int, int]) -> dict[str, np.ndarray]:
    missing = sorted(set(_SPEC) - set(data))
    if missing:
        raise MapError(apath, f"map arrays lack {missing}")
    k, f, e = counts
    n_words = len(data["bow_words"])
    lead = {"kf_": k, "feat_": f, "edge_": e, "bow_w": n_words}
    for name, (dtype, shape) in _SPEC.items():
        a = data[name]
        n = k + 1 if name.endswith("_start") else next(v for p, v in lead.items() if name.startswith(p))
        if a.dtype != np.dtype(dtype) or a.shape != (n, *shape):
            raise MapError(apath, f"array {name} is {a.shape} {a.dtype}, expected {(n, *shape)} {dtype}")
    for name, total in (("feat_start", f), ("bow_start", n_words)):
        s = data[name]
        if s[0] != 0 or s[-1] != total or np.any(np.diff(s) < 0):
            raise MapError(apath, f"array {name} is not a valid offset table")
    if not np.all(np.isfinite(data["kf_T_W_B"])) or not np.all(np.isfinite(data["edge_T_a_b"])):
        raise MapError(apath, "non-finite keyframe or edge poses")
    if e and (data["edge_ab"].min() < 0 or data["edge_ab"].max() >= k):
        raise MapError(apath, "a pose-graph edge names a keyframe outside the map")
    return {name: data[name] for name in _SPEC}
