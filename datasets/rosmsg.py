"""ROS messages and bag files through ``rosbags``: typestores, message construction, atomic writers.

Bag kinds (:func:`bag_kind`): ``ros1`` (a ``.bag`` file), ``sqlite3`` (rosbag2 ``.db3`` file or a
rosbag2 folder whose ``metadata.yaml`` says so) and ``mcap`` (rosbag2 ``.mcap`` file or folder).
ROS 1 messages use the Noetic typestore, rosbag2 ones the Humble typestore; both name types in
the ROS 2 spelling (``sensor_msgs/msg/Image``), which is what rosbags uses for either version.

Time: ``builtin_interfaces/msg/Time`` (sec, nanosec) <-> int64 ns, exactly.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from vio.errors import DatasetError, VioError

__all__ = ["BAG_SUFFIXES", "BagWriter", "bag_kind", "build", "header", "is_bag", "kind_for_output", "ns_of",
           "open_bag_writer", "require_rosbags", "stamp", "typestore"]

BAG_SUFFIXES = {".bag": "ros1", ".db3": "sqlite3", ".mcap": "mcap"}

# tf2_msgs/TFMessage is not in rosbags' Noetic store; its definition is one line.
_ROS1_EXTRA = {"tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms"}


def require_rosbags() -> None:
    """Raise a one-line VioError naming the extra when rosbags is not installed."""
    try:
        import rosbags.highlevel  # noqa: F401
    except ImportError:
        raise VioError("ROS bag support needs the 'bags' extra: pip install vio[bags]") from None


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` names a bag: a .bag/.db3/.mcap file or a rosbag2 folder (with metadata.yaml)."""
    p = Path(path)
    return p.suffix.lower() in BAG_SUFFIXES or (p.is_dir() and (p / "metadata.yaml").is_file())


def bag_kind(path: str | Path) -> str:
    """``ros1``, ``sqlite3`` or ``mcap`` for an existing bag path (a rosbag2 folder: from its metadata.yaml)."""
    p = Path(path)
    if p.suffix.lower() in BAG_SUFFIXES:
        return BAG_SUFFIXES[p.suffix.lower()]
    meta = p / "metadata.yaml"
    try:
        text = meta.read_text(encoding="utf-8")
    except OSError as err:
        raise DatasetError(meta, f"cannot read rosbag2 metadata: {err.strerror or err}") from None
    for kind in ("mcap", "sqlite3"):
        if f"storage_identifier: {kind}" in text:
            return kind
    raise DatasetError(meta, "storage_identifier is neither sqlite3 nor mcap")


@functools.cache
def typestore(ros1: bool) -> Any:
    """The rosbags typestore used for writing (Noetic for ROS 1 plus TFMessage, Humble for ROS 2); shared."""
    require_rosbags()
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    store = get_typestore(Stores.ROS1_NOETIC)
    for name, text in _ROS1_EXTRA.items():
        store.register(get_types_from_msg(text, name))
    return store


def _default(ts: Any, node: tuple[Any, Any]) -> Any:
    """Default value of one field definition node (rosbags ``Nodetype`` tuples)."""
    import numpy as np  # here, not at the top: `vio --help` reaches this module and needs no numpy
    from rosbags.interfaces import Nodetype

    kind, detail = node
    if kind == Nodetype.BASE:
        name = detail[0]
        return "" if name == "string" else False if name == "bool" else 0.0 if name.startswith("float") else 0
    if kind == Nodetype.NAME:
        return build(ts, detail)
    sub, count = detail
    if sub[0] == Nodetype.BASE and sub[1][0] != "string":
        dt = {"byte": "uint8", "char": "uint8", "octet": "uint8"}.get(sub[1][0], sub[1][0])
        return np.zeros(count if kind == Nodetype.ARRAY else 0, dtype=np.dtype(dt))
    return [_default(ts, sub) for _ in range(count if kind == Nodetype.ARRAY else 0)]


def build(ts: Any, typename: str, **fields: Any) -> Any:
    """A ``typename`` message of store ``ts``; fields not given get their zero value.

    Filling the rest with defaults lets one call build the ROS 1 and the ROS 2 variant of a
    message (Header has ``seq`` only in ROS 1; Marker has more fields in ROS 2). Unknown
    field names raise VioError.
    """
    cls = ts.types[typename]
    _, defs = ts.fielddefs[typename]
    names = {n for n, _ in defs}
    if unknown := set(fields) - names:
        raise VioError(f"{typename} has no field(s) {sorted(unknown)}")
    values = {n: fields[n] if n in fields else _default(ts, node) for n, node in defs}
    return cls(**values)


def stamp(ts: Any, t_ns: int) -> Any:
    """``builtin_interfaces/msg/Time`` of an int64 ns timestamp (exact)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return build(ts, "builtin_interfaces/msg/Time", sec=sec, nanosec=nsec)


def ns_of(time_msg: Any) -> int:
    """int64 ns of a ``builtin_interfaces/msg/Time`` (exact)."""
    return int(time_msg.sec) * 1_000_000_000 + int(time_msg.nanosec)


def header(ts: Any, t_ns: int, frame_id: str, seq: int = 0) -> Any:
    """``std_msgs/msg/Header`` with stamp ``t_ns`` [ns] (``seq`` is kept in ROS 1 only)."""
    fields = {"stamp": stamp(ts, t_ns), "frame_id": frame_id}
    if any(n == "seq" for n, _ in ts.fielddefs["std_msgs/msg/Header"][1]):
        fields["seq"] = seq
    return build(ts, "std_msgs/msg/Header", **fields)


class BagWriter:
    """Write one bag atomically: nothing appears under ``path`` until :meth:`close` succeeds.

    ``kind`` is ``ros1``, ``sqlite3`` or ``mcap``; ``path`` ending in ``.bag``/``.db3``/``.mcap``
    becomes that single file, any other name a rosbag2 folder (metadata.yaml + storage file).
    Use as a context manager; an exception removes everything written.
    """

    def __init__(self, path: str | Path, kind: str) -> None:
        require_rosbags()
        if kind not in ("ros1", "sqlite3", "mcap"):
            raise VioError(f"unknown bag kind {kind!r} (ros1, sqlite3, mcap)")
        self.path = Path(path)
        self.kind = kind
        suffix = self.path.suffix.lower()
        if suffix in BAG_SUFFIXES and BAG_SUFFIXES[suffix] != kind:
            raise VioError(f"{self.path}: a {suffix} file cannot hold a {kind} bag")
        if kind == "ros1" and suffix != ".bag":
            raise VioError(f"{self.path}: a ROS 1 bag must be a .bag file")
        self.ros1 = kind == "ros1"
        self.ts = typestore(self.ros1)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=self.path.parent))
        stem = self.path.stem if suffix in BAG_SUFFIXES else self.path.name
        if self.ros1:
            from rosbags.rosbag1 import Writer

            self._target = self._tmp / self.path.name
            self._writer = Writer(self._target)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self._target = self._tmp / stem
            plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer(self._target, version=9, storage_plugin=plugin)
        self._writer.open()
        self._conns: dict[str, tuple[Any, str]] = {}

    def topic(self, name: str, typename: str) -> None:
        """Declare topic ``name`` of message type ``typename`` (ROS 2 spelling)."""
        conn = self._writer.add_connection(name, typename, typestore=self.ts)
        self._conns[name] = (conn, typename)

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        """Serialise ``msg`` and write it on ``topic`` with log time ``t_ns`` [ns]."""
        conn, typename = self._conns[topic]
        data = self.ts.serialize_ros1(msg, typename) if self.ros1 else self.ts.serialize_cdr(msg, typename)
        self._writer.write(conn, int(t_ns), data)

    def close(self) -> Path:
        """Finish the bag and move it to ``path``; returns ``path``."""
        self._writer.close()
        if self.ros1:
            produced = self._target
        elif self.path.suffix.lower() in BAG_SUFFIXES:
            produced = self._target / f"{self._target.name}{self.path.suffix.lower()}"
        else:
            produced = self._target
        if self.path.is_dir() and not self.path.is_symlink():
            shutil.rmtree(self.path)
        elif self.path.exists():
            self.path.unlink()
        os.replace(produced, self.path)
        shutil.rmtree(self._tmp, ignore_errors=True)
        return self.path

    def abort(self) -> None:
        """Drop everything written."""
        with contextlib.suppress(Exception):
            self._writer.close()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self.abort()


@contextlib.contextmanager
def open_bag_writer(path: str | Path, kind: str) -> Iterator[BagWriter]:
    """``with open_bag_writer(p, kind) as w: ...``: closes (publishing ``p``) on success, aborts otherwise."""
    writer = BagWriter(path, kind)
    try:
        yield writer
    except BaseException:
        writer.abort()
        raise
    writer.close()


def kind_for_output(path: str | Path, storage: str | None = None) -> str:
    """Bag kind of an output path: from its suffix, else ``storage`` (a rosbag2 folder; default mcap)."""
    suffix = Path(path).suffix.lower()
    if suffix in BAG_SUFFIXES:
        kind = BAG_SUFFIXES[suffix]
        if storage is not None and storage != kind:
            raise VioError(f"{path}: the suffix {suffix} means a {kind} bag, but --storage {storage} was given")
        return kind
    if storage == "ros1":
        raise VioError(f"{path}: a ROS 1 bag must be a .bag file")
    return storage or "mcap"
