"""MCAP bags in the layout rosbag2 writes and reads (no rosbag2 needed).

Writing follows rosbag2's ``mcap`` storage plugin and the ``ros2`` profile of
the MCAP well-known registry:

* header profile ``ros2``;
* one schema per message type: encoding ``ros2msg``, name ``pkg/msg/Type``,
  data the full ``.msg`` text followed by every (transitive) dependency after
  a line of 80 ``=`` and ``MSG: pkg/Type`` (:func:`msg_definition_text`);
* one channel per topic: message encoding ``cdr``, metadata
  ``offered_qos_profiles`` (YAML) and ``topic_type_hash`` (RIHS01);
* chunked, zstd-compressed, with message indexes and a summary holding a
  Statistics record (rosbag2's reader requires one);
* a ``rosbag2`` metadata record whose ``serialized_metadata`` is the bag
  metadata at version 9, so rosbag2 decodes the QoS strings correctly.

A bag is either a bare ``.mcap`` file or a rosbag2 directory
(``<dir>/<dir name>_0.mcap`` plus ``metadata.yaml``, version 9).

This module does not import rclpy; :func:`deserialize` imports it lazily.
"""

from __future__ import annotations

import atexit
import functools
import heapq
import importlib
import importlib.util
import json
import os
import re
import struct
import sys
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import yaml

__all__ = [
    "BagError",
    "BagReader",
    "BagWriter",
    "DEFAULT_QOS_PROFILES_YAML",
    "METADATA_VERSION",
    "deserialize",
    "find_interface_file",
    "get_message_class",
    "msg_definition_text",
    "normalize_type_name",
    "qos_profile_dict",
    "qos_profiles_yaml",
    "type_description_hash",
]

#: rosbag2 metadata version written (rosbag2_storage's yaml.hpp: v9 stores
#: ``offered_qos_profiles`` as a YAML sequence with policy names as strings).
METADATA_VERSION = 9

_SEPARATOR = "=" * 80
_ROS_DISTRO_DEFAULT = "jazzy"

#: Builtin field types of the .msg format (rosidl_adapter); never a dependency.
PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char",
    "float32", "float64",
    "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
    "string", "wstring",
})

_NAME = r"[A-Za-z][A-Za-z0-9_]*"
_TYPE_NAME_RE = re.compile(rf"^({_NAME})/(?:(msg)/)?({_NAME})$")
# A field type token: base type, optional string bound, optional array suffix,
# e.g. "float64", "string<=256", "geometry_msgs/Point[]", "Range[<=1]",
# "string<=10[3]".
_FIELD_TYPE_RE = re.compile(
    rf"^(?P<base>{_NAME}(?:/{_NAME}){{0,2}})"
    r"(?:<=(?P<bound>\d+))?"
    r"(?:\[(?P<array><=\d+|\d*)\])?$")


class BagError(RuntimeError):
    """A bag cannot be written or read as asked; the message says why."""


# --------------------------------------------------------------------------
# Type names and .msg files
# --------------------------------------------------------------------------

def _split_type_name(type_name: str) -> tuple[str, str]:
    match = _TYPE_NAME_RE.match(type_name.strip())
    if not match:
        raise ValueError(
            f"message type {type_name!r}: expected 'pkg/msg/Type' or 'pkg/Type'")
    return match.group(1), match.group(3)


def normalize_type_name(type_name: str) -> str:
    """``'nav_msgs/Odometry'`` or ``'nav_msgs/msg/Odometry'`` -> the latter."""
    pkg, name = _split_type_name(type_name)
    return f"{pkg}/msg/{name}"


def _share_dir_candidates(pkg: str) -> list[Path]:
    """Directories that may be ``share/<pkg>``, most authoritative first.

    1. the ament index (``AMENT_PREFIX_PATH``, as after sourcing a setup file);
    2. the prefix the package's Python module is installed under
       (``<prefix>/lib/pythonX.Y/site-packages/<pkg>`` -> ``<prefix>/share/<pkg>``),
       which is where the PyPI ROS wheels and colcon installs put it;
    3. the running interpreter's prefixes (a venv and its base).
    """
    out: list[Path] = []
    if os.environ.get("AMENT_PREFIX_PATH"):
        try:
            from ament_index_python.packages import (
                PackageNotFoundError,
                get_package_share_directory,
            )
            try:
                out.append(Path(get_package_share_directory(pkg)))
            except (PackageNotFoundError, ValueError, LookupError):
                pass
        except ImportError:
            pass
        for prefix in os.environ["AMENT_PREFIX_PATH"].split(os.pathsep):
            if prefix:
                out.append(Path(prefix) / "share" / pkg)
    try:
        spec = importlib.util.find_spec(pkg)
    except (ImportError, ValueError):
        spec = None
    if spec is not None:
        locations = list(spec.submodule_search_locations or [])
        if not locations and spec.origin:
            locations = [str(Path(spec.origin).parent)]
        for loc in locations:
            site_dir = Path(loc).resolve().parent
            # <prefix>/lib/pythonX.Y/site-packages -> <prefix>
            out.append(site_dir.parent.parent.parent / "share" / pkg)
    for prefix in (sys.prefix, sys.base_prefix):
        out.append(Path(prefix) / "share" / pkg)
    seen: set[Path] = set()
    unique = []
    for p in out:
        if p not in seen:
            seen.add(p)
            unique.append(p)
    return unique


def find_interface_file(type_name: str, extension: str = ".msg") -> Path:
    """Path of ``share/<pkg>/msg/<Type><extension>`` for a message type.

    Raises :class:`LookupError` naming every directory searched.
    """
    pkg, name = _split_type_name(type_name)
    tried = []
    for share in _share_dir_candidates(pkg):
        candidate = share / "msg" / f"{name}{extension}"
        if candidate.is_file():
            return candidate
        tried.append(str(candidate))
    raise LookupError(
        f"no {extension} file for {pkg}/msg/{name}; looked in: " + ", ".join(tried))


def _field_type_dependency(line: str, package: str) -> str | None:
    """The message type a .msg line refers to (``pkg/Type``), or None.

    Comments, blank lines, constants (``byte OK=0``), default values
    (``float64 w 1``), builtins, bounded strings (``string<=256 name``) and
    array suffixes (``Range[<=1]``, ``Point[]``, ``float64[9]``) are handled.
    """
    text = line.strip()
    if not text or text.startswith("#"):
        return None
    token = text.split(None, 1)[0]
    match = _FIELD_TYPE_RE.match(token)
    if not match:
        raise ValueError(f"cannot parse field type {token!r} in line {line!r}")
    base = match.group("base")
    if base in PRIMITIVE_TYPES:
        return None
    parts = base.split("/")
    if len(parts) == 1:
        return f"{package}/{parts[0]}"
    if len(parts) == 2:
        return f"{parts[0]}/{parts[1]}"
    if parts[1] != "msg":
        raise ValueError(f"field type {base!r} is not a message type")
    return f"{parts[0]}/{parts[2]}"


def msg_dependencies(text: str, package: str) -> list[str]:
    """Sorted direct dependencies (``pkg/Type``) of a .msg text."""
    deps = set()
    for line in text.splitlines():
        dep = _field_type_dependency(line, package)
        if dep is not None:
            deps.add(dep)
    return sorted(deps)


def msg_definition_text(type_name: str) -> str:
    """The ``ros2msg`` schema data for ``type_name``, as rosbag2 writes it.

    The type's own ``.msg`` text, then for every transitive dependency, depth
    first, each dependency list sorted and each type once: ``"\\n"``, 80 ``=``,
    ``"\\nMSG: pkg/Type\\n"`` and that type's ``.msg`` text.
    """
    pkg, name = _split_type_name(type_name)
    seen: set[str] = set()

    def expand(dep_pkg: str, dep_name: str, depth: int) -> str:
        if depth > 50:
            raise ValueError(f"dependency depth exceeded resolving {type_name}")
        text = find_interface_file(f"{dep_pkg}/{dep_name}").read_text(encoding="utf-8")
        result = text
        for dep in msg_dependencies(text, dep_pkg):
            if dep in seen:
                continue
            seen.add(dep)
            sub_pkg, sub_name = dep.split("/")
            result += f"\n{_SEPARATOR}\nMSG: {dep}\n" + expand(sub_pkg, sub_name, depth + 1)
        return result

    return expand(pkg, name, 0)


def type_description_hash(type_name: str) -> str:
    """The RIHS01 type hash rosidl generated for ``type_name``, or ``''``.

    Read from ``share/<pkg>/msg/<Type>.json`` (``type_hashes``).
    """
    wanted = normalize_type_name(type_name)
    try:
        path = find_interface_file(wanted, ".json")
        data = json.loads(path.read_text(encoding="utf-8"))
    except (LookupError, OSError, ValueError):
        return ""
    for entry in data.get("type_hashes", []):
        if entry.get("type_name") == wanted:
            return str(entry.get("hash_string", ""))
    return ""


# --------------------------------------------------------------------------
# QoS profiles in rosbag2's YAML (metadata version 9)
# --------------------------------------------------------------------------

# rmw enum values -> the names rmw_qos_*_policy_to_str() returns.
_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                4: "best_available"}
_DURABILITY = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
               4: "best_available"}
_LIVELINESS = {0: "system_default", 1: "automatic", 3: "manual_by_topic", 4: "unknown",
               5: "best_available"}


def _policy_name(value: Any, table: Mapping[int, str], what: str) -> str:
    if isinstance(value, int) and not isinstance(value, bool):
        if value not in table:
            raise ValueError(f"QoS {what} {value!r}: not one of {sorted(table)}")
        return table[value]
    name = getattr(value, "name", value)
    if not isinstance(name, str) or name.lower() not in table.values():
        raise ValueError(f"QoS {what} {value!r}: not one of {sorted(table.values())}")
    return name.lower()


def _duration(ns: int) -> dict[str, int]:
    ns = int(ns)
    if ns < 0:
        raise ValueError(f"QoS duration {ns} ns is negative")
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def qos_profile_dict(*, history: Any = "keep_last", depth: int = 10,
                     reliability: Any = "reliable", durability: Any = "volatile",
                     deadline_ns: int = 0, lifespan_ns: int = 0,
                     liveliness: Any = "system_default",
                     liveliness_lease_duration_ns: int = 0,
                     avoid_ros_namespace_conventions: bool = False) -> dict[str, Any]:
    """One QoS profile as rosbag2 (metadata v9) serializes it.

    Policies may be given as rmw integers (rclpy's IntEnum policies are
    accepted as they are) or as names (``'best_effort'``). Durations are in
    nanoseconds; rclpy's ``Infinite`` is 2**63-1 ns.  Defaults are rclpy's
    default profile (keep last 10, reliable, volatile).
    """
    return {
        "history": _policy_name(history, _HISTORY, "history"),
        "depth": int(depth),
        "reliability": _policy_name(reliability, _RELIABILITY, "reliability"),
        "durability": _policy_name(durability, _DURABILITY, "durability"),
        "deadline": _duration(deadline_ns),
        "lifespan": _duration(lifespan_ns),
        "liveliness": _policy_name(liveliness, _LIVELINESS, "liveliness"),
        "liveliness_lease_duration": _duration(liveliness_lease_duration_ns),
        "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions),
    }


def qos_profiles_yaml(profiles: Sequence[Mapping[str, Any]]) -> str:
    """YAML text of a list of :func:`qos_profile_dict` profiles."""
    return yaml.safe_dump([dict(p) for p in profiles], sort_keys=False,
                          default_flow_style=False)


def _parse_qos_profiles_yaml(text: str) -> list[dict[str, Any]]:
    if text is None or not str(text).strip():
        return []
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"offered_qos_profiles is not YAML: {exc}") from None
    if data is None:
        return []
    if not isinstance(data, list) or not all(isinstance(p, dict) for p in data):
        raise ValueError(
            f"offered_qos_profiles must be a YAML list of profiles, got {data!r}")
    return data


#: One rclpy-default profile: what a plain ``create_publisher(T, name, 10)`` offers.
DEFAULT_QOS_PROFILES_YAML = qos_profiles_yaml([qos_profile_dict()])


# --------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------

def _library_string() -> str:
    try:
        from importlib.metadata import version
        cf = version("carry_follower")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        cf = "unknown"
    try:
        from mcap import __version__ as mcap_version
    except ImportError:
        mcap_version = "unknown"
    return f"carry_follower {cf} (mcap-python {mcap_version})"


_OPEN_WRITERS: "weakref.WeakSet[BagWriter]" = weakref.WeakSet()


@atexit.register
def _close_open_writers() -> None:
    # A writer still open at interpreter exit is finished, not left without
    # its summary (normal exits, sys.exit, uncaught exceptions).
    for writer in list(_OPEN_WRITERS):
        try:
            writer.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


@dataclass
class _Topic:
    name: str
    type_name: str
    channel_id: int
    qos_yaml: str
    type_hash: str
    count: int = 0


#: An MCAP Message record's opcode, length and fields before the data.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE = 0x05


def _widen(record, first: bool, log_time: int) -> None:
    """Extend ``record``'s message time span (mcap's Statistics or
    Chunk) to ``log_time``; ``first``: it holds no message yet."""
    if first or log_time < record.message_start_time:
        record.message_start_time = log_time
    if log_time > record.message_end_time:
        record.message_end_time = log_time


class _FastMessages:
    """``mcap.writer.Writer.add_message`` without its per-message objects.

    The library builds a ``Message`` dataclass and packs it field by field
    with a seek back for the length: at the sub-step rate of a lockstep run
    that cost more than taking the message.  This appends the same Message
    record (one ``struct.pack``) to the chunk being built and keeps the
    same chunk index, message index and statistics the library keeps, so
    the file is byte for byte the one the library writes (a test holds it).
    It needs the internals of the pinned ``mcap`` version:
    :meth:`attach` returns None where they are not as expected, and the
    writer uses the library's own path.
    """

    __slots__ = ("_chunk", "_stats", "_chunk_size", "_finalize", "_index")

    def __init__(self, chunk: Any, stats: Any, chunk_size: int, finalize: Any,
                 index: type) -> None:
        self._index = index
        self._chunk = chunk
        self._stats = stats
        self._chunk_size = chunk_size
        self._finalize = finalize

    @classmethod
    def attach(cls, writer: Any, chunk_size: int) -> "_FastMessages | None":
        try:
            from mcap.records import MessageIndex
            chunk = writer._Writer__chunk_builder
            stats = writer._Writer__statistics
            finalize = writer._Writer__maybe_finalize_chunk
            ok = (chunk is not None and writer._Writer__chunk_size == chunk_size
                  and isinstance(chunk.message_indices, dict)
                  and hasattr(chunk.record_writer, "_buffer")
                  and hasattr(stats, "channel_message_counts"))
        except (AttributeError, ImportError):
            return None
        if not ok:
            return None
        return cls(chunk, stats, chunk_size, finalize, MessageIndex)

    def add(self, channel_id: int, sequence: int, log_time: int, publish_time: int,
            data: bytes) -> None:
        stats = self._stats
        _widen(stats, stats.message_count == 0, log_time)
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1

        chunk = self._chunk
        _widen(chunk, chunk.num_messages == 0, log_time)
        buf = chunk.record_writer._buffer
        offset = buf.tell()
        index = chunk.message_indices.get(channel_id)
        if index is None:
            index = chunk.message_indices[channel_id] = self._index(
                channel_id=channel_id, records=[])
        index.records.append((log_time, offset))
        chunk.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, 22 + len(data), channel_id,
                                     sequence, log_time, publish_time))
        buf.write(data)
        if offset + 31 + len(data) > self._chunk_size:
            self._finalize()


class BagWriter:
    """Write ROS 2 CDR messages to an MCAP bag rosbag2 and rosbags can read.

    ``path`` ending in ``.mcap`` (or ``storage='mcap'``): a bare MCAP file.
    Otherwise (or ``storage='rosbag2'``): a rosbag2 directory holding
    ``<name>_0.mcap`` and ``metadata.yaml``.  The target must not exist
    (as with ``ros2 bag record``) unless ``overwrite=True``.

    Chunks are closed and written to disk at least every ``flush_interval_s``
    of wall time (and whenever ``chunk_size`` bytes are buffered), so a
    process killed without a chance to :meth:`close` loses at most that much;
    :class:`BagReader` recovers what was flushed.  :meth:`close` writes the
    summary (with Statistics) and ``metadata.yaml``; it is idempotent, safe
    from ``finally`` blocks, and runs at interpreter exit for writers left
    open.  All methods are thread-safe.
    """

    def __init__(self, path: str | os.PathLike, storage: str = "auto", *,
                 compression: str = "zstd", chunk_size: int = 768 * 1024,
                 flush_interval_s: float | None = 1.0, ros_distro: str | None = None,
                 overwrite: bool = False) -> None:
        from mcap.writer import CompressionType, Writer

        path = Path(path)
        if storage == "auto":
            storage = "mcap" if path.suffix == ".mcap" else "rosbag2"
        if storage not in ("mcap", "rosbag2"):
            raise ValueError(f"storage {storage!r}: must be 'auto', 'mcap' or 'rosbag2'")
        compressions = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                        "none": CompressionType.NONE}
        if compression not in compressions:
            raise ValueError(f"compression {compression!r}: must be one of {list(compressions)}")
        if flush_interval_s is not None and not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s {flush_interval_s!r}: must be > 0 or None")

        self.path = path
        self.storage = storage
        self.compression = compression
        self.ros_distro = ros_distro or os.environ.get("ROS_DISTRO") or _ROS_DISTRO_DEFAULT
        if storage == "mcap":
            if path.exists() and not overwrite:
                raise FileExistsError(f"bag {path} exists already; not overwriting")
            path.parent.mkdir(parents=True, exist_ok=True)
            self.mcap_path = path
            self.metadata_path: Path | None = None
        else:
            if path.exists():
                if not path.is_dir():
                    raise FileExistsError(f"bag directory {path} exists and is not a directory")
                if any(path.iterdir()) and not overwrite:
                    raise FileExistsError(f"bag directory {path} exists already; not overwriting")
            path.mkdir(parents=True, exist_ok=True)
            self.mcap_path = path / f"{path.resolve().name}_0.mcap"
            self.metadata_path = path / "metadata.yaml"
            if overwrite:
                for stale in (self.mcap_path, self.metadata_path):
                    if stale.exists():
                        stale.unlink()

        self._lock = threading.Lock()
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._count = 0
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self._closed = False
        self._file = open(self.mcap_path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=compressions[compression])
        self._writer.start(profile="ros2", library=_library_string())
        self._file.flush()
        self._fast = _FastMessages.attach(self._writer, chunk_size)
        _OPEN_WRITERS.add(self)

    # -- registration and writing ------------------------------------------

    def add_topic(self, name: str, type_name: str,
                  qos_profiles_yaml: str = DEFAULT_QOS_PROFILES_YAML, *,
                  definition: str | None = None) -> None:
        """Register a topic (schema + channel). Re-adding the same topic and
        type is a no-op; another type on a known topic is an error.

        ``qos_profiles_yaml``: the publishers' offered profiles in rosbag2's
        YAML (a list, see :func:`qos_profiles_yaml`); ``''`` for none known.
        ``definition``: schema text; by default :func:`msg_definition_text`.
        """
        type_name = normalize_type_name(type_name)
        profiles = _parse_qos_profiles_yaml(qos_profiles_yaml)
        qos_text = qos_profiles_yaml if profiles else ""
        with self._lock:
            self._check_open()
            known = self._topics.get(name)
            if known is not None:
                if known.type_name != type_name:
                    raise BagError(f"topic {name} is recorded as {known.type_name}, "
                                   f"cannot add it again as {type_name}")
                return
            schema_id = self._schemas.get(type_name)
            if schema_id is None:
                text = msg_definition_text(type_name) if definition is None else definition
                schema_id = self._writer.register_schema(
                    name=type_name, encoding="ros2msg", data=text.encode("utf-8"))
                self._schemas[type_name] = schema_id
            type_hash = type_description_hash(type_name)
            channel_id = self._writer.register_channel(
                topic=name, message_encoding="cdr", schema_id=schema_id,
                metadata={"offered_qos_profiles": qos_text, "topic_type_hash": type_hash})
            self._topics[name] = _Topic(name, type_name, channel_id, qos_text, type_hash)

    def write(self, topic: str, cdr_bytes: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialized message (bytes as rclpy hands them over)."""
        log_time_ns = int(log_time_ns)
        if log_time_ns < 0:
            raise ValueError(f"log_time_ns {log_time_ns}: must be >= 0")
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if not isinstance(cdr_bytes, bytes):
            cdr_bytes = bytes(cdr_bytes)
        with self._lock:
            if self._closed:
                self._check_open()
            entry = self._topics.get(topic)
            if entry is None:
                raise BagError(f"topic {topic} was not added to the bag")
            if self._fast is not None:
                self._fast.add(entry.channel_id, entry.count, log_time_ns,
                               publish_time_ns, cdr_bytes)
            else:
                self._writer.add_message(channel_id=entry.channel_id, log_time=log_time_ns,
                                         data=cdr_bytes, publish_time=publish_time_ns,
                                         sequence=entry.count)
            entry.count += 1
            self._count += 1
            if self._start_ns is None:
                self._start_ns = self._end_ns = log_time_ns
            elif log_time_ns < self._start_ns:
                self._start_ns = log_time_ns
            elif log_time_ns > self._end_ns:
                self._end_ns = log_time_ns
            if (self._flush_interval is not None
                    and time.monotonic() - self._last_flush >= self._flush_interval):
                self._flush_locked()

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file."""
        with self._lock:
            self._check_open()
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._writer.flush()
        self._last_flush = time.monotonic()

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"bag {self.path} is closed")

    # -- state ---------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        return self._count

    def topic_counts(self) -> dict[str, int]:
        with self._lock:
            return {t.name: t.count for t in self._topics.values()}

    def topics(self) -> dict[str, str]:
        with self._lock:
            return {t.name: t.type_name for t in self._topics.values()}

    # -- closing -------------------------------------------------------------

    def bag_metadata(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` mapping (metadata version 9)."""
        start = self._start_ns or 0
        duration = 0 if self._start_ns is None else self._end_ns - self._start_ns
        rel = self.mcap_path.name
        return {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self._count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": t.name,
                        "type": t.type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": _parse_qos_profiles_yaml(t.qos_yaml),
                        "type_description_hash": t.type_hash,
                    },
                    "message_count": t.count,
                }
                for t in self._topics.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [rel],
            "files": [{
                "path": rel,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": self._count,
            }],
            "custom_data": None,
            "ros_distro": self.ros_distro,
        }

    def close(self) -> None:
        """Finish the bag: summary, Statistics, rosbag2 metadata. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            _OPEN_WRITERS.discard(self)
            try:
                info = self.bag_metadata()
                self._writer.add_metadata("rosbag2", {
                    "serialized_metadata": yaml.safe_dump(info, sort_keys=False),
                    "ROS_DISTRO": self.ros_distro,
                })
                self._writer.finish()
                self._file.flush()
                try:
                    os.fsync(self._file.fileno())
                except OSError:
                    pass
            finally:
                self._file.close()
            if self.metadata_path is not None:
                tmp = self.metadata_path.with_suffix(".yaml.tmp")
                tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info},
                                              sort_keys=False), encoding="utf-8")
                os.replace(tmp, self.metadata_path)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # A writer dropped without close() still leaves a finished bag.
        if not getattr(self, "_closed", True):
            try:
                self.close()
            except Exception:  # noqa: BLE001 - never raise from a finalizer
                pass

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"BagWriter({str(self.path)!r}, {self.storage}, {state}, {self._count} messages)"


# --------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------

@dataclass
class _FileIndex:
    path: Path
    complete: bool                       # summary present and readable
    channels: dict[int, tuple[str, str, str]]   # id -> (topic, type, qos yaml)
    counts: dict[int, int]
    start_ns: int | None
    end_ns: int | None
    messages: list[tuple[int, int, int, bytes]] | None  # scanned: (log, order, ch, data)
    header_profile: str
    header_library: str


_MCAP_MAGIC = b"\x89MCAP0\r\n"


def _index_file(path: Path) -> _FileIndex:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise BagError(f"{path} is not an MCAP file")
        f.seek(0)
        try:
            reader = make_reader(f)
            header = reader.get_header()
            summary = reader.get_summary()
        except Exception:  # noqa: BLE001 - no readable footer/summary: scan instead
            summary = None
        if summary is not None and summary.statistics is not None:
            channels = {}
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id)
                channels[cid] = (ch.topic, schema.name if schema else "",
                                 ch.metadata.get("offered_qos_profiles", ""))
            stats = summary.statistics
            counts = dict(stats.channel_message_counts)
            start = stats.message_start_time if stats.message_count else None
            end = stats.message_end_time if stats.message_count else None
            return _FileIndex(path, True, channels, counts, start, end, None,
                              header.profile, header.library)
    return _scan_file(path)


def _scan_file(path: Path) -> _FileIndex:
    """Read an unfinished MCAP (no summary, maybe cut mid-record) linearly,
    keeping every record up to the first unreadable one."""
    from mcap.records import Channel, Chunk, Header, Message, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str, str]] = {}
    counts: dict[int, int] = {}
    messages: list[tuple[int, int, int, bytes]] = []
    profile = library = ""

    def take(record: Any) -> None:
        nonlocal profile, library
        if isinstance(record, Header):
            profile, library = record.profile, record.library
        elif isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = (record.topic, schemas.get(record.schema_id, ""),
                                   record.metadata.get("offered_qos_profiles", ""))
        elif isinstance(record, Message):
            if record.channel_id in channels:
                messages.append((record.log_time, len(messages), record.channel_id,
                                 bytes(record.data)))
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1

    with open(path, "rb") as f:
        records = StreamReader(f, skip_magic=False).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception:  # noqa: BLE001 - truncated tail: keep what was read
                break
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record)
                except Exception:  # noqa: BLE001 - damaged chunk: stop here
                    break
                for sub in inner:
                    take(sub)
            else:
                take(record)
    messages.sort()
    start = messages[0][0] if messages else None
    end = max(m[0] for m in messages) if messages else None
    return _FileIndex(path, False, channels, counts, start, end, messages, profile, library)


class BagReader:
    """Read a bare ``.mcap`` file or a rosbag2 directory of MCAP files.

    Bags whose writer was killed before closing (no summary, no
    ``metadata.yaml``) are read by a linear scan up to the last complete
    chunk; :attr:`complete` tells which case applies.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.metadata: dict[str, Any] | None = None
        if self.path.is_dir():
            meta_path = self.path / "metadata.yaml"
            if meta_path.is_file():
                data = yaml.safe_load(meta_path.read_text(encoding="utf-8")) or {}
                self.metadata = data.get("rosbag2_bagfile_information")
                if self.metadata is None:
                    raise BagError(f"{meta_path}: no rosbag2_bagfile_information")
                storage = self.metadata.get("storage_identifier")
                if storage != "mcap":
                    raise BagError(f"{self.path}: storage {storage!r} is not supported "
                                   "(only mcap)")
                files = [self.path / p for p in self.metadata.get("relative_file_paths", [])]
                # rosbag2 before v4 stored paths including the bag directory.
                files = [p if p.is_file() else self.path / p.name for p in files]
            else:
                files = sorted(self.path.glob("*.mcap"), key=_split_index)
            if not files:
                raise BagError(f"{self.path}: no MCAP files")
        elif self.path.is_file():
            files = [self.path]
        else:
            raise FileNotFoundError(f"bag {self.path} does not exist")
        missing = [str(p) for p in files if not p.is_file()]
        if missing:
            raise BagError(f"{self.path}: missing bag files {missing}")
        self.files = files
        self._index = [_index_file(p) for p in files]

    # -- summary ---------------------------------------------------------------

    @property
    def complete(self) -> bool:
        """True when every file was closed properly (has its summary)."""
        return all(ix.complete for ix in self._index)

    @property
    def profile(self) -> str:
        return self._index[0].header_profile

    @property
    def library(self) -> str:
        return self._index[0].header_library

    def topics(self) -> dict[str, str]:
        """Topic name -> message type (``pkg/msg/Type``)."""
        out: dict[str, str] = {}
        for ix in self._index:
            for topic, type_name, _ in ix.channels.values():
                out.setdefault(topic, type_name)
        return out

    def qos_profiles(self, topic: str) -> str:
        """The ``offered_qos_profiles`` YAML stored for a topic."""
        for ix in self._index:
            for name, _, qos in ix.channels.values():
                if name == topic:
                    return qos
        raise KeyError(topic)

    def topic_counts(self) -> dict[str, int]:
        out: dict[str, int] = {t: 0 for t in self.topics()}
        for ix in self._index:
            for cid, (topic, _, _) in ix.channels.items():
                out[topic] += ix.counts.get(cid, 0)
        return out

    @property
    def message_count(self) -> int:
        return sum(self.topic_counts().values())

    @property
    def start_time_ns(self) -> int | None:
        times = [ix.start_ns for ix in self._index if ix.start_ns is not None]
        return min(times) if times else None

    @property
    def end_time_ns(self) -> int | None:
        times = [ix.end_ns for ix in self._index if ix.end_ns is not None]
        return max(times) if times else None

    # -- messages --------------------------------------------------------------

    def messages(self, topics: Iterable[str] | None = None
                 ) -> Iterator[tuple[str, str, int, bytes]]:
        """``(topic, type_name, log_time_ns, cdr_bytes)`` in log-time order
        (ties in file order)."""
        wanted = None if topics is None else set([topics] if isinstance(topics, str)
                                                  else topics)
        streams = [self._file_messages(ix, wanted) for ix in self._index]
        if len(streams) == 1:
            yield from streams[0]
        else:
            yield from heapq.merge(*streams, key=lambda m: m[2])

    def _file_messages(self, ix: _FileIndex, wanted: set[str] | None
                       ) -> Iterator[tuple[str, str, int, bytes]]:
        if ix.messages is not None:
            for log_time, _, cid, data in ix.messages:
                topic, type_name, _ = ix.channels[cid]
                if wanted is None or topic in wanted:
                    yield topic, type_name, log_time, data
            return
        from mcap.reader import make_reader

        with open(ix.path, "rb") as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages(
                    topics=None if wanted is None else sorted(wanted), log_time_order=True):
                yield (channel.topic, schema.name if schema else "", message.log_time,
                       bytes(message.data))

    def close(self) -> None:
        """Nothing is held open between calls; kept for symmetry."""

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _split_index(path: Path) -> tuple[int, str]:
    match = re.search(r"_(\d+)\.mcap$", path.name)
    return (int(match.group(1)) if match else 0, path.name)


# --------------------------------------------------------------------------
# Decoding (needs the ROS Python message packages)
# --------------------------------------------------------------------------

def get_message_class(type_name: str) -> type:
    """The Python message class of ``pkg/msg/Type``.

    Looked up once per type name: without ``rosidl_runtime_py`` (the PyPI
    ROS wheels lack it) every failed import of it searched the whole
    ``sys.path`` again, about 0.25 ms, which was most of the cost of
    :func:`deserialize` on a bag's messages."""
    return _message_class(normalize_type_name(type_name))


@functools.lru_cache(maxsize=None)
def _message_class(type_name: str) -> type:
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        get_message = None
    if get_message is not None:
        return get_message(type_name)
    # rosidl_runtime_py is not shipped with the PyPI ROS wheels; this is what
    # its get_message() does.
    pkg, name = _split_type_name(type_name)
    module = importlib.import_module(f"{pkg}.msg")
    try:
        return getattr(module, name)
    except AttributeError:
        raise ValueError(f"message type {type_name} not found in {pkg}.msg") from None


def deserialize(type_name: str, cdr: bytes) -> Any:
    """Decode CDR bytes into a ROS message object (imports rclpy lazily)."""
    from rclpy.serialization import deserialize_message

    return deserialize_message(bytes(cdr), get_message_class(type_name))
