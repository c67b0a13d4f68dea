"""EuRoC / Kalibr ``sensor.yaml`` files: read and write in the upstream layout.

EuRoC's files start with OpenCV's ``%YAML:1.0`` directive, which plain YAML
parsers reject, and store matrices as ``{rows, cols, data}`` mappings
(optionally tagged ``!!opencv-matrix`` with a ``dt`` field, as written by
``cv::FileStorage``). :func:`read_sensor_yaml` accepts both and returns every
such mapping as a ``(rows, cols)`` float64 array.

Frames: ``T_BS`` is the sensor -> body transform (``T_B_S``, body = IMU),
translation in metres.

The writers reproduce EuRoC's own layout (directive line, comments, key order,
``T_BS`` as a plain ``cols/rows/data`` mapping), so the files parse with
``cv::FileStorage`` (Kimera-VIO, OpenVINS) as well as with this module.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vio.datasets.table import read_text_file
from vio.errors import DatasetError
from vio.fsutil import atomic_write_text
from vio.types import CameraModel, DistortionModel, ImuNoise

__all__ = [
    "read_sensor_yaml",
    "read_camera_yaml",
    "read_imu_yaml",
    "read_body_T_BS",
    "write_camera_yaml",
    "write_imu_yaml",
    "write_generic_yaml",
    "write_body_yaml",
    "parse_distortion_model",
]

# Accepted spellings of the distortion model (lower case).
_DISTORTION_NAMES: dict[str, DistortionModel] = {
    "radial-tangential": DistortionModel.RADTAN,
    "radtan": DistortionModel.RADTAN,
    "plumb_bob": DistortionModel.RADTAN,
    "equidistant": DistortionModel.EQUIDISTANT,
    "equi": DistortionModel.EQUIDISTANT,
    "fisheye": DistortionModel.EQUIDISTANT,
    "none": DistortionModel.NONE,
}

# YAML 1.1 (PyYAML) reads "1e-5" (no dot) as a string; OpenCV writes such numbers.
_FLOAT_RE = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)


class _SensorLoader(yaml.SafeLoader):
    """SafeLoader with OpenCV's matrix tag and OpenCV-style floats."""


_SensorLoader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
for _ch in list("-+0123456789."):
    _SensorLoader.yaml_implicit_resolvers[_ch] = [
        (tag, rx) for tag, rx in _SensorLoader.yaml_implicit_resolvers.get(_ch, []) if tag != "tag:yaml.org,2002:float"
    ]
_SensorLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789."))


def _construct_opencv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict[str, Any]:
    return loader.construct_mapping(node, deep=True)  # type: ignore[arg-type]


for _tag in ("tag:yaml.org,2002:opencv-matrix", "!opencv-matrix", "tag:yaml.org,2002:opencv-nd-matrix"):
    _SensorLoader.add_constructor(_tag, _construct_opencv_matrix)


def _is_matrix(value: Any) -> bool:
    return isinstance(value, dict) and {"rows", "cols", "data"} <= set(value) and set(value) <= {"rows", "cols", "data", "dt"}


def _to_matrix(path: Path, key: str, value: dict[str, Any], row: int | None) -> np.ndarray:
    rows, cols, data = value["rows"], value["cols"], value["data"]
    if not (isinstance(rows, int) and isinstance(cols, int) and rows > 0 and cols > 0):
        raise DatasetError(path, f"{key}: rows and cols must be positive integers, got {rows!r} x {cols!r}", row)
    if not isinstance(data, list):
        data = [data]
    if len(data) != rows * cols:
        raise DatasetError(path, f"{key}: data has {len(data)} values, expected rows*cols = {rows * cols}", row)
    try:
        arr = np.array([float(x) for x in data], dtype=np.float64)
    except (TypeError, ValueError):
        bad = next(x for x in data if not _is_number(x))
        raise DatasetError(path, f"{key}: matrix entry {bad!r} is not a number", row) from None
    return arr.reshape(rows, cols)


def _is_number(x: Any) -> bool:
    if isinstance(x, bool):
        return False
    try:
        float(x)
    except (TypeError, ValueError):
        return False
    return True


def _load(path: str | Path) -> tuple[dict[str, Any], dict[str, int]]:
    """Parse a sensor.yaml -> (values, 1-based line of each top-level key)."""
    path = Path(path)
    text = read_text_file(path, "calibration file" if path.name.endswith((".yaml", ".yml")) else "file")
    lines = text.splitlines()
    # Blank out directives ('%YAML:1.0', '%YAML 1.0') and the document marker, keeping line numbers.
    for i, line in enumerate(lines):
        s = line.strip()
        if s.startswith("%"):
            lines[i] = ""
        elif s == "---":
            lines[i] = ""
            break
        elif s and not s.startswith("#"):
            break
    clean = "\n".join(lines) + "\n"
    if not clean.strip():
        raise DatasetError(path, "empty sensor.yaml")
    loader = _SensorLoader(clean)
    try:
        node = loader.get_single_node()
        if node is None:
            raise DatasetError(path, "empty sensor.yaml")
        if not isinstance(node, yaml.MappingNode):
            raise DatasetError(path, "malformed sensor.yaml: expected 'key: value' lines at top level",
                               node.start_mark.line + 1)
        key_lines = {}
        for k, _ in node.value:
            if isinstance(k, yaml.ScalarNode):
                key_lines[str(k.value)] = k.start_mark.line + 1
        data = loader.construct_document(node)
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        row = mark.line + 1 if mark is not None else None
        reason = (err.problem or err.context or "syntax error").strip()
        raise DatasetError(path, f"malformed sensor.yaml: {reason}", row) from None
    except yaml.YAMLError as err:
        raise DatasetError(path, f"malformed sensor.yaml: {str(err).splitlines()[0]}") from None
    finally:
        loader.dispose()
    if not isinstance(data, dict):
        raise DatasetError(path, "malformed sensor.yaml: expected a mapping at top level")
    out: dict[str, Any] = {}
    for key, value in data.items():
        key = str(key)
        out[key] = _to_matrix(path, key, value, key_lines.get(key)) if _is_matrix(value) else value
    return out, key_lines


def read_sensor_yaml(path: str | Path) -> dict[str, Any]:
    """Read a EuRoC/Kalibr/OpenCV ``sensor.yaml`` into a dict.

    Accepts the ``%YAML:1.0`` directive and ``!!opencv-matrix`` tags; every
    ``{rows, cols, data}`` mapping becomes a ``(rows, cols)`` float64 array.
    Raises DatasetError (with the line where known) for a missing, empty or
    malformed file.
    """
    return _load(path)[0]


# ----------------------------------------------------------------------------- typed readers


def _get(path: Path, data: dict[str, Any], lines: dict[str, int], key: str) -> Any:
    if key not in data:
        raise DatasetError(path, f"missing key '{key}'")
    return data[key]


def _numbers(path: Path, data: dict[str, Any], lines: dict[str, int], key: str, n: int | tuple[int, ...]) -> list[float]:
    value = _get(path, data, lines, key)
    counts = (n,) if isinstance(n, int) else n
    row = lines.get(key)
    if isinstance(value, np.ndarray):
        value = value.ravel().tolist()
    if not isinstance(value, list) or len(value) not in counts:
        want = " or ".join(map(str, counts))
        raise DatasetError(path, f"{key}: expected a list of {want} numbers, got {value!r}", row)
    if not all(_is_number(v) for v in value):
        raise DatasetError(path, f"{key}: expected numbers, got {value!r}", row)
    out = [float(v) for v in value]
    if not all(math.isfinite(v) for v in out):
        raise DatasetError(path, f"{key}: NaN or inf in {value!r}", row)
    return out


def _positive(path: Path, data: dict[str, Any], lines: dict[str, int], key: str) -> float:
    value = _get(path, data, lines, key)
    if not _is_number(value) or not (math.isfinite(float(value)) and float(value) > 0):
        raise DatasetError(path, f"{key}: expected a positive number, got {value!r}", lines.get(key))
    return float(value)


def _T_BS(path: Path, data: dict[str, Any], lines: dict[str, int]) -> np.ndarray:
    """Validated (4, 4) T_BS (sensor -> body) of a parsed sensor.yaml."""
    key = "T_BS"
    value = _get(path, data, lines, key)
    row = lines.get(key)
    if not isinstance(value, np.ndarray):
        raise DatasetError(path, f"{key}: expected a matrix with rows, cols and data, got {value!r}", row)
    if value.shape != (4, 4):
        raise DatasetError(path, f"{key}: expected a 4x4 matrix, got {value.shape[0]}x{value.shape[1]}", row)
    if not np.all(np.isfinite(value)):
        raise DatasetError(path, f"{key}: NaN or inf entries", row)
    if not np.allclose(value[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise DatasetError(path, f"{key}: not a rigid transform, last row must be [0, 0, 0, 1], got {value[3].tolist()}", row)
    R = value[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-4:
        raise DatasetError(path, f"{key}: rotation part is not orthonormal (max |R^T R - I| = {err:.3g})", row)
    if np.linalg.det(R) < 0:
        raise DatasetError(path, f"{key}: rotation part has det -1 (a reflection, not a rotation)", row)
    return value


def parse_distortion_model(name: str) -> DistortionModel:
    """Map a sensor.yaml distortion model name to the enum; ValueError if unknown."""
    try:
        return _DISTORTION_NAMES[str(name).strip().lower()]
    except KeyError:
        raise ValueError(name) from None


def read_camera_yaml(path: str | Path) -> CameraModel:
    """Read a EuRoC camera ``sensor.yaml`` -> :class:`CameraModel` (``T_B_C`` = ``T_BS``).

    Validates: sensor_type camera (if given), pinhole camera_model, resolution
    (2 positive integers), intrinsics (fu fv cu cv, positive focal lengths,
    principal point inside the image), distortion model name and coefficient
    count, rate_hz > 0, and ``T_BS`` in SE(3).
    """
    path = Path(path)
    data, lines = _load(path)
    st = data.get("sensor_type", "camera")
    if str(st).lower() != "camera":
        raise DatasetError(path, f"sensor_type is {st!r}, expected 'camera'", lines.get("sensor_type"))
    model = data.get("camera_model", "pinhole")
    if str(model).lower() != "pinhole":
        raise DatasetError(path, f"camera_model {model!r} is not supported (only 'pinhole')", lines.get("camera_model"))
    res = _get(path, data, lines, "resolution")
    if isinstance(res, np.ndarray) and res.size == 2 and np.all(res == np.round(res)):
        res = [int(v) for v in res.ravel()]
    if (
        not isinstance(res, list)
        or len(res) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in res)
    ):
        raise DatasetError(path, f"resolution: expected [width, height] as 2 positive integers, got {res!r}",
                           lines.get("resolution"))
    width, height = res
    fx, fy, cx, cy = _numbers(path, data, lines, "intrinsics", 4)
    if not (fx > 0 and fy > 0):
        raise DatasetError(path, f"intrinsics: focal lengths must be positive, got fu={fx} fv={fy}", lines.get("intrinsics"))
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise DatasetError(
            path, f"intrinsics: principal point ({cx}, {cy}) lies outside the {width}x{height} image",
            lines.get("intrinsics"),
        )
    dname = data.get("distortion_model", "none")
    try:
        dmodel = parse_distortion_model(dname)
    except ValueError:
        known = ", ".join(sorted(_DISTORTION_NAMES))
        raise DatasetError(path, f"distortion_model {dname!r} is not supported (known: {known})",
                           lines.get("distortion_model")) from None
    if dmodel is DistortionModel.NONE and "distortion_coefficients" not in data:
        coeffs = [0.0, 0.0, 0.0, 0.0]
    else:
        coeffs = _numbers(path, data, lines, "distortion_coefficients", (4, 5) if dmodel is DistortionModel.RADTAN else 4)
        if len(coeffs) == 5:
            if coeffs[4] != 0.0:
                raise DatasetError(path, f"distortion_coefficients: k3 = {coeffs[4]} is not supported (4 radtan "
                                   "coefficients k1 k2 p1 p2 only)", lines.get("distortion_coefficients"))
            coeffs = coeffs[:4]
        if dmodel is DistortionModel.NONE and any(coeffs):
            raise DatasetError(path, f"distortion_model is 'none' but distortion_coefficients are {coeffs}",
                               lines.get("distortion_coefficients"))
    rate = _positive(path, data, lines, "rate_hz") if "rate_hz" in data else 20.0
    T_BS = _T_BS(path, data, lines)
    return CameraModel(
        width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy,
        distortion_model=dmodel, distortion=tuple(coeffs), T_B_C=T_BS, rate_hz=rate,
    )


def read_imu_yaml(path: str | Path) -> ImuNoise:
    """Read a EuRoC IMU ``sensor.yaml`` -> :class:`ImuNoise` (densities in continuous time)."""
    path = Path(path)
    data, lines = _load(path)
    st = data.get("sensor_type", "imu")
    if str(st).lower() != "imu":
        raise DatasetError(path, f"sensor_type is {st!r}, expected 'imu'", lines.get("sensor_type"))
    return ImuNoise(
        gyro_noise_density=_positive(path, data, lines, "gyroscope_noise_density"),
        gyro_random_walk=_positive(path, data, lines, "gyroscope_random_walk"),
        acc_noise_density=_positive(path, data, lines, "accelerometer_noise_density"),
        acc_random_walk=_positive(path, data, lines, "accelerometer_random_walk"),
        rate_hz=_positive(path, data, lines, "rate_hz"),
        T_B_S=_T_BS(path, data, lines),
    )


def read_body_T_BS(path: str | Path) -> np.ndarray:
    """Read the validated (4, 4) ``T_BS`` (sensor -> body) [m] of any sensor.yaml."""
    path = Path(path)
    data, lines = _load(path)
    return _T_BS(path, data, lines)


# ----------------------------------------------------------------------------- writers


def _fmt(x: float) -> str:
    """Shortest round-trip decimal that YAML 1.1 and cv::FileStorage both read as a float."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot write non-finite value {x} to sensor.yaml")
    s = repr(x)
    if "e" in s:
        mant, exp = s.split("e")
        if "." not in mant:
            mant += ".0"
        s = f"{mant}e{exp}"
    return s


def _fmt_rate(rate: float) -> str:
    rate = float(rate)
    return str(int(rate)) if rate.is_integer() else _fmt(rate)


def _scalar(text: str) -> str:
    """A one-line YAML scalar: plain when it round-trips, else double-quoted."""
    text = " ".join(str(text).split())
    if text:
        try:
            if yaml.load(f"k: {text}", Loader=_SensorLoader) == {"k": text} and "#" not in text:
                return text
        except yaml.YAMLError:
            pass
    return json.dumps(text, ensure_ascii=False)


def _matrix_block(key: str, M: np.ndarray) -> str:
    M = np.asarray(M, dtype=np.float64)
    rows, cols = M.shape
    vals = [[_fmt(v) for v in r] for r in M]
    # EuRoC's alignment: continuation rows indented under the first value, a leading '-' one column left.
    indent = len("  data: [")
    body = ",\n".join(
        (" " * (indent - (r[0].startswith("-") and i > 0)) if i else "") + ", ".join(r) for i, r in enumerate(vals)
    )
    return f"{key}:\n  cols: {cols}\n  rows: {rows}\n  data: [{body}]\n"


def _check_T(T_BS: np.ndarray) -> np.ndarray:
    T = np.asarray(T_BS, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_BS must be a finite 4x4 matrix, got shape {T.shape}")
    return T


def write_camera_yaml(path: str | Path, cam: CameraModel, comment: str = "") -> None:
    """Write a camera ``sensor.yaml`` in EuRoC's exact layout (``T_BS`` = ``cam.T_B_C``)."""
    dist = list(cam.distortion) if cam.distortion_model is not DistortionModel.NONE else [0.0] * 4
    text = (
        "%YAML:1.0\n"
        "# General sensor definitions.\n"
        "sensor_type: camera\n"
        f"comment: {_scalar(comment)}\n"
        "\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        + _matrix_block("T_BS", _check_T(cam.T_B_C))
        + "\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {_fmt_rate(cam.rate_hz)}\n"
        f"resolution: [{int(cam.width)}, {int(cam.height)}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: [{_fmt(cam.fx)}, {_fmt(cam.fy)}, {_fmt(cam.cx)}, {_fmt(cam.cy)}] #fu, fv, cu, cv\n"
        f"distortion_model: {cam.distortion_model.value}\n"
        f"distortion_coefficients: [{', '.join(_fmt(d) for d in dist)}]\n"
        "\n"
    )
    atomic_write_text(path, text)


def write_imu_yaml(path: str | Path, noise: ImuNoise, comment: str = "") -> None:
    """Write an IMU ``sensor.yaml`` in EuRoC's exact layout (``T_BS`` = ``noise.T_B_S``)."""
    text = (
        "%YAML:1.0\n"
        "#Default imu sensor yaml file\n"
        "sensor_type: imu\n"
        f"comment: {_scalar(comment)}\n"
        "\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        + _matrix_block("T_BS", _check_T(noise.T_B_S))
        + f"rate_hz: {_fmt_rate(noise.rate_hz)}\n"
        "\n"
        "# inertial sensor noise model parameters (static)\n"
        f"gyroscope_noise_density: {_fmt(noise.gyro_noise_density)}     # [ rad / s / sqrt(Hz) ]   ( gyro \"white noise\" )\n"
        f"gyroscope_random_walk: {_fmt(noise.gyro_random_walk)}       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )\n"
        f"accelerometer_noise_density: {_fmt(noise.acc_noise_density)}  # [ m / s^2 / sqrt(Hz) ]   ( accel \"white noise\" )\n"
        f"accelerometer_random_walk: {_fmt(noise.acc_random_walk)}    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )\n"
        "\n"
    )
    atomic_write_text(path, text)


def write_generic_yaml(path: str | Path, sensor_type: str, T_BS: np.ndarray, comment: str = "") -> None:
    """Write a ``sensor.yaml`` with only sensor_type, comment and ``T_BS`` (e.g. ground truth, vicon0)."""
    text = (
        "%YAML:1.0\n"
        "# General sensor definitions.\n"
        f"sensor_type: {_scalar(sensor_type)}\n"
        f"comment: {_scalar(comment)}\n"
        "\n"
        "# Sensor extrinsics wrt. the body-frame. This is the transformation of the\n"
        "# tracking prima to the body frame.\n"
        + _matrix_block("T_BS", _check_T(T_BS))
    )
    atomic_write_text(path, text)


def write_body_yaml(path: str | Path, comment: str = "") -> None:
    """Write EuRoC's ``mav0/body.yaml`` (a directive and a comment line)."""
    atomic_write_text(path, f"%YAML:1.0\ncomment: {_scalar(comment)}\n")
