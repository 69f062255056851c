"""MCAP recording and replay of every trial, policy, progress report and refusal.

The files are ROS 2 MCAP as ``ros2 bag record -s mcap`` (rosbag2 Jazzy) writes
them, so ``ros2 bag info/play``, Foxglove and ``rosbags`` read them:

* header profile ``ros2``;
* one schema per type, encoding ``ros2msg``, name ``pkg/msg/Type``, text = the
  full ``.msg`` definition followed, for each dependency, by a line of 80 ``=``
  and ``MSG: pkg/Type`` (rosbag2's ``LocalMessageDefinitionSource`` algorithm;
  the ``.msg`` files are read from the installed share directories, with an
  embedded comment-free copy as fallback);
* channels with ``message_encoding`` ``cdr`` and metadata
  ``offered_qos_profiles`` (YAML, as rosbag2 Jazzy writes it) and
  ``topic_type_hash`` (RIHS01, when the installed ``.json`` gives it);
* a ``rosbag2`` metadata record (``serialized_metadata``) written on close, and
  an ``isps`` metadata record (testbed, format) written first.

Durability
----------
A trial is durable once :meth:`BagWriter.write_trial` returns: every message is
written as its own uncompressed chunk (``chunk_size=0``: the chunk is closed as
soon as it holds one message, so it carries its own CRC and message index),
then the file is flushed to the OS (which alone survives ``kill -9``) and
``os.fsync``-ed (which survives a power cut).  A file cut off anywhere has no
summary or footer; :func:`read_bag` then scans the records from the start and
keeps every complete, CRC-valid chunk, i.e. every trial up to the last one
written in full.

This module imports rclpy (for CDR serialization) only when messages are
encoded or decoded, never a node or DDS.
"""
from __future__ import annotations

import json
import os
import re
import struct
import sys
import time
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.records import (
    Channel,
    Chunk,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from isps_ros import __version__, wire
from isps_ros.trial import Trial

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: format tag of the ``isps`` metadata record
BAG_FORMAT = "isps_bag/1"
#: ROS distribution written into the rosbag2 metadata
ROS_DISTRO = "jazzy"
#: RMW "infinite" duration as rosbag2 records it for offered profiles
_INF = (9223372036, 854775807)

# --------------------------------------------------------------------------------------
# Message definitions (ros2msg)
# --------------------------------------------------------------------------------------

#: comment-free copies of the standard definitions, used when no share directory has them
EMBEDDED_DEFINITIONS: dict[str, str] = {
    "std_msgs/msg/Float64MultiArray": "MultiArrayLayout  layout\nfloat64[]         data\n",
    "std_msgs/msg/UInt8MultiArray": "MultiArrayLayout  layout\nuint8[]           data\n",
    "std_msgs/msg/MultiArrayLayout": "MultiArrayDimension[] dim\nuint32 data_offset\n",
    "std_msgs/msg/MultiArrayDimension": "string label\nuint32 size\nuint32 stride\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "diagnostic_msgs/msg/DiagnosticArray": "std_msgs/Header header\nDiagnosticStatus[] status\n",
    "diagnostic_msgs/msg/DiagnosticStatus": (
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n"
        "byte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values\n"
    ),
    "diagnostic_msgs/msg/KeyValue": "string key\nstring value\n",
}

_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string", "wstring"}


def _share_dirs() -> list[Path]:
    dirs = [Path(p) / "share" for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    dirs.append(Path(sys.prefix) / "share")
    return dirs


def _full_name(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise ValueError(f"not a ROS type name: {type_name!r}")


def _find_share_file(type_name: str, ext: str) -> Path | None:
    pkg, ns, name = _full_name(type_name)
    for d in _share_dirs():
        p = d / pkg / ns / f"{name}{ext}"
        if p.is_file():
            return p
    return None


def message_definition_text(type_name: str) -> str:
    """``.msg`` text of one type: the installed file if found, else :data:`EMBEDDED_DEFINITIONS`."""
    p = _find_share_file(type_name, ".msg")
    if p is not None:
        return p.read_text()
    pkg, ns, name = _full_name(type_name)
    return EMBEDDED_DEFINITIONS[f"{pkg}/{ns}/{name}"]


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for m in _FIELD_TYPE_RE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVES:
            continue
        deps.add(t if "/" in t else f"{package}/{t}")
    return sorted(deps)


def full_message_definition(type_name: str) -> str:
    """The ``ros2msg`` schema text of ``type_name`` (top level, then every dependency).

    Follows rosbag2's ``LocalMessageDefinitionSource::get_full_text``: each
    dependency, depth first in sorted order and once only, is preceded by
    ``"\\n" + "=" * 80 + "\\nMSG: pkg/Type\\n"``.
    """
    seen: set[str] = set()

    def rec(name: str) -> str:
        pkg = _full_name(name)[0]
        text = message_definition_text(name)
        out = text
        for dep in _dependencies(text, pkg):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + "=" * 80 + "\n" + f"MSG: {dep}\n" + rec(dep)
        return out

    return rec(type_name)


def type_hash(type_name: str) -> str:
    """RIHS01 type hash from the installed ``.json`` type description, or ``""``."""
    p = _find_share_file(type_name, ".json")
    if p is None:
        return ""
    try:
        for h in json.loads(p.read_text())["type_hashes"]:
            if h["type_name"] == type_name:
                return h["hash_string"]
    except (ValueError, KeyError):
        pass
    return ""


def qos_yaml(topic: str) -> str:
    """``offered_qos_profiles`` of a protocol topic, as rosbag2 Jazzy writes it (YAML list)."""
    q = wire.TOPIC_QOS[topic]
    inf = f"\n    sec: {_INF[0]}\n    nsec: {_INF[1]}"
    return (
        f"- history: keep_last\n  depth: {q['depth']}\n  reliability: {q['reliability']}\n"
        f"  durability: {q['durability']}\n  deadline:{inf}\n  lifespan:{inf}\n"
        f"  liveliness: automatic\n  liveliness_lease_duration:{inf}\n"
        "  avoid_ros_namespace_conventions: false\n"
    )


# --------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------


class BagError(Exception):
    """A bag cannot be read (not MCAP, unreadable) or is for the wrong testbed."""


class MissingBagError(BagError, FileNotFoundError):
    """The bag file does not exist."""


class BagWriter:
    """Write a ROS 2 MCAP bag of the protocol topics, durably.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file to create.
    testbed : str
        Recorded in the ``isps`` metadata record.
    sync : bool
        ``os.fsync`` after every message (default).  ``False`` still flushes to
        the OS after every message, which survives ``kill -9`` but not a power cut.
    overwrite : bool
        Replace an existing file (default: refuse, a recording is precious).
    topics : sequence of str
        Topics to register (default: the four recorded protocol topics).
    testbed_options : dict or None
        The ``gym_*`` options of a gym testbed, recorded (JSON) in the ``isps`` metadata
        record so that offline learning and replay rebuild the same policy class.
    metadata : dict or None
        Extra entries of the ``isps`` metadata record (e.g. ``repaired_from``).

    Examples
    --------
    >>> with BagWriter("run.mcap", testbed="lqr") as bag:     # doctest: +SKIP
    ...     bag.write_policy(announcement)
    ...     bag.write_trial(trial, sender="sim_lqr", state_names=("x",), action_names=("u",))
    """

    def __init__(self, path, testbed: str, *, sync: bool = True, overwrite: bool = False,
                 topics=wire.RECORDED_TOPICS, testbed_options: dict | None = None, metadata: dict | None = None):
        self.path = Path(path)
        self.testbed = testbed
        self.sync = sync
        self._file = open(self.path, "wb" if overwrite else "xb")
        self._writer = McapWriter(
            self._file, chunk_size=0, compression=CompressionType.NONE, index_types=IndexType.ALL,
            use_chunking=True, enable_crcs=True,
        )
        self._writer.start(profile="ros2", library=f"isps_ros {__version__} (python mcap)")
        meta = {"format": BAG_FORMAT, "testbed": testbed, "created_ns": str(time.time_ns())}
        if testbed_options:
            meta["testbed_options"] = json.dumps(testbed_options, sort_keys=True)
        meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._writer.add_metadata("isps", meta)
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._first_ns: int | None = None
        self._last_ns = 0
        for topic in topics:
            self._register(topic)
        self._sync()
        if sync:
            _fsync_dir(self.path.parent)
        self.closed = False

    def _register(self, topic: str) -> int:
        type_name = wire.TOPIC_TYPES[topic]
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                type_name, "ros2msg", full_message_definition(type_name).encode())
        meta = {"offered_qos_profiles": qos_yaml(topic)}
        h = type_hash(type_name)
        if h:
            meta["topic_type_hash"] = h
        cid = self._writer.register_channel(topic, "cdr", self._schemas[type_name], meta)
        self._channels[topic] = cid
        self._counts[topic] = 0
        return cid

    def _sync(self) -> None:
        self._file.flush()
        if self.sync:
            os.fsync(self._file.fileno())

    def commit(self) -> None:
        """Flush and ``os.fsync`` now, whatever ``sync`` is (group commit: one fsync for many messages)."""
        self._file.flush()
        os.fsync(self._file.fileno())

    def write(self, topic: str, msg_or_raw, log_time_ns: int | None = None) -> None:
        """Write one message (object, or CDR bytes exactly as received) and make it durable."""
        if self.closed:
            raise BagError(f"{self.path}: bag is closed")
        raw = bytes(msg_or_raw) if isinstance(msg_or_raw, (bytes, bytearray, memoryview)) else wire.serialize(msg_or_raw)
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        cid = self._channels.get(topic) or self._register(topic)
        self._writer.add_message(cid, log_time=t, data=raw, publish_time=t, sequence=self._counts[topic])
        self._counts[topic] += 1
        self._first_ns = t if self._first_ns is None else min(self._first_ns, t)
        self._last_ns = max(self._last_ns, t)
        self._sync()

    def write_trial(self, trial_or_msg, sender: str = "", state_names=None, action_names=None,
                    theta_names=None, log_time_ns: int | None = None) -> None:
        """Record a trial: a :class:`Trial` (encoded with :func:`wire.trial_to_msg`), a message or raw bytes."""
        if isinstance(trial_or_msg, Trial):
            trial_or_msg = wire.trial_to_msg(trial_or_msg, sender, state_names, action_names, theta_names)
        self.write(wire.TRIAL_TOPIC, trial_or_msg, log_time_ns)

    def write_policy(self, policy_or_msg, log_time_ns: int | None = None) -> None:
        """Record a policy announcement (dataclass, message or raw bytes)."""
        if isinstance(policy_or_msg, wire.PolicyAnnouncement):
            policy_or_msg = wire.policy_to_msg(policy_or_msg)
        self.write(wire.POLICY_TOPIC, policy_or_msg, log_time_ns)

    def write_progress(self, values_or_msg, message: str = "", log_time_ns: int | None = None) -> None:
        """Record a progress report (a dict of values, a DiagnosticArray or raw bytes)."""
        if isinstance(values_or_msg, dict):
            values_or_msg = wire.encode_progress(values_or_msg, self.testbed, message)
        self.write(wire.PROGRESS_TOPIC, values_or_msg, log_time_ns)

    def write_refused(self, refused: wire.Refused, log_time_ns: int | None = None) -> None:
        """Record a refused message (its raw bytes and the reason)."""
        self.write(wire.REFUSED_TOPIC, wire.refused_to_msg(refused), log_time_ns)

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return dict(self._counts)

    def close(self) -> None:
        """Write the rosbag2 metadata record, the summary and the footer; close the file."""
        if self.closed:
            return
        self._writer.add_metadata("rosbag2", {"serialized_metadata": self._rosbag2_metadata()})
        self._writer.finish()
        self.commit()
        self._file.close()
        self.closed = True

    def _rosbag2_metadata(self) -> str:
        start = self._first_ns or 0
        dur = max(0, self._last_ns - start)
        n = sum(self._counts.values())
        lines = [
            "rosbag2_bagfile_information:", "  version: 9", "  storage_identifier: mcap",
            "  duration:", f"    nanoseconds: {dur}",
            "  starting_time:", f"    nanoseconds_since_epoch: {start}",
            f"  message_count: {n}", "  topics_with_message_count:",
        ]
        for topic, count in self._counts.items():
            qos = "\n".join("          " + ln for ln in qos_yaml(topic).splitlines())
            lines += [
                "    - topic_metadata:", f"        name: {topic}", f"        type: {wire.TOPIC_TYPES[topic]}",
                "        serialization_format: cdr", "        offered_qos_profiles:", qos,
                f'        type_description_hash: "{type_hash(wire.TOPIC_TYPES[topic])}"',
                f"      message_count: {count}",
            ]
        lines += [
            '  compression_format: ""', '  compression_mode: ""',
            "  relative_file_paths:", f"    - {self.path.name}",
            "  files:", f"    - path: {self.path.name}", "      starting_time:",
            f"        nanoseconds_since_epoch: {start}", "      duration:", f"        nanoseconds: {dur}",
            f"      message_count: {n}",
            "  custom_data: ~", f"  ros_distro: {ROS_DISTRO}",
        ]
        return "\n".join(lines) + "\n"

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------
# Reader (complete and cut-off files)
# --------------------------------------------------------------------------------------


@dataclass
class RawMessage:
    """One recorded message: topic, type, log time (ns) and CDR bytes."""

    topic: str
    type_name: str
    log_time_ns: int
    data: bytes


@dataclass
class ScanResult:
    """Every complete record of an MCAP file, read front to back.

    Attributes
    ----------
    messages : list of RawMessage
    metadata : dict of str to dict
        Metadata records by name.
    profile : str
    complete : bool
        The footer and closing magic were reached.
    end_offset : int
        Byte offset just after the last complete record used.
    file_size : int
    stop_reason : str
        Why scanning stopped ("footer", or what was cut or corrupt).
    corrupt : bool
        Scanning stopped at a damaged record (CRC mismatch, unparsable) that is *not*
        the last one in the file: records after it are unreadable, so trials may be
        missing from the middle of the recording.  A damaged *last* record is a torn
        write (crash or power cut while writing) and counts as cut off, not corrupt.
    """

    messages: list[RawMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    profile: str = ""
    complete: bool = False
    end_offset: int = 0
    file_size: int = 0
    stop_reason: str = ""
    corrupt: bool = False


_RECORD_READERS = {
    0x01: Header.read, 0x03: Schema.read, 0x04: Channel.read, 0x06: Chunk.read,
    0x0C: Metadata.read, 0x02: Footer.read,
}


def scan_mcap(path) -> ScanResult:
    """Read every complete record of an MCAP file, tolerating a cut-off or corrupt tail.

    Records are framed by (opcode, length); a record whose length runs past the
    end of the file, a chunk whose CRC fails, or an unparsable record ends the
    scan, keeping everything before it.

    Raises
    ------
    MissingBagError
        The file does not exist.
    BagError
        It is not an MCAP file (bad magic or no header record).
    """
    path = Path(path)
    if not path.exists():
        raise MissingBagError(f"bag {str(path)!r} does not exist")
    if path.is_dir():
        raise BagError(f"bag {str(path)!r} is a directory; give the .mcap file")
    res = ScanResult(file_size=path.stat().st_size)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        if f.read(8) != MCAP_MAGIC:
            raise BagError(f"{str(path)!r} is not an MCAP file (bad magic)")
        pos = 8
        first = True
        while True:
            hdr = f.read(9)
            if not hdr:
                res.stop_reason = f"file ends at byte {pos} without a footer"
                break
            if len(hdr) < 9:
                res.stop_reason = f"record header cut at byte {pos}"
                break
            opcode, length = struct.unpack("<BQ", hdr)
            if pos + 9 + length > res.file_size:
                res.stop_reason = (f"record (opcode 0x{opcode:02x}, {length} bytes) at byte {pos} "
                                   f"is cut off by the end of the file at byte {res.file_size}")
                break
            body = f.read(length)
            reader = _RECORD_READERS.get(opcode)
            try:
                rec = None
                if opcode == 0x05:
                    rec = Message.read(ReadDataStream(BytesIO(body)), length)
                elif reader is not None:
                    rec = reader(ReadDataStream(BytesIO(body)))
                inner = breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else [rec]
            except Exception as exc:  # noqa: BLE001 - any parse failure is a corrupt tail
                if first:
                    raise BagError(f"{str(path)!r} is not a readable MCAP file ({exc})") from None
                after = res.file_size - (pos + 9 + length)
                res.corrupt = after > 0
                res.stop_reason = (f"corrupt record (opcode 0x{opcode:02x}) at byte {pos}: {exc}"
                                   + (f"; {after} bytes after it unread" if after > 0 else " (torn last record)"))
                break
            if first:
                if not isinstance(rec, Header):
                    raise BagError(f"{str(path)!r} is not a valid MCAP file (first record is not a header)")
                res.profile = rec.profile
                first = False
            for r in inner:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Message):
                    ch = channels.get(r.channel_id)
                    if ch is None:
                        continue
                    sc = schemas.get(ch.schema_id)
                    res.messages.append(RawMessage(ch.topic, sc.name if sc else "", r.log_time, bytes(r.data)))
                elif isinstance(r, Metadata):
                    res.metadata[r.name] = dict(r.metadata)
            pos += 9 + length
            res.end_offset = pos
            if isinstance(rec, Footer):
                tail = f.read(8)
                res.complete = tail == MCAP_MAGIC
                res.stop_reason = "footer" if res.complete else f"footer at byte {pos - 9 - length} lacks the closing magic"
                break
    return res


@dataclass
class BagContents:
    """What a bag holds, decoded.

    Attributes
    ----------
    path : Path
    trials : list of Trial
        Every trial recorded, in order, duplicates (same trial id) dropped.
    policies : list of wire.PolicyAnnouncement
    progress : list of dict
    refused : list of wire.Refused
    testbed : str or None
    complete : bool
        The file was closed properly (summary and footer present).
    corrupt : bool
        A damaged record in the middle stopped the reading (see :class:`ScanResult`).
    n_recovered : int
        ``len(trials)``.
    duplicates : int
        Trial messages dropped as duplicates.
    errors : list of str
        Recorded messages that could not be decoded (one line each).
    message : str
        One line saying what was read.
    testbed_options : dict
        The ``gym_*`` options recorded by :class:`BagWriter` (empty when none were).
    """

    path: Path
    trials: list[Trial]
    policies: list[wire.PolicyAnnouncement]
    progress: list[dict[str, Any]]
    refused: list[wire.Refused]
    testbed: str | None
    complete: bool
    n_recovered: int
    duplicates: int
    errors: list[str]
    message: str
    corrupt: bool = False
    testbed_options: dict = field(default_factory=dict)


def read_bag(path) -> BagContents:
    """Read a bag written by :class:`BagWriter`, complete or cut off by a crash.

    Raises
    ------
    MissingBagError, BagError
    """
    scan = scan_mcap(path)
    trials: list[Trial] = []
    seen: set[str] = set()
    policies, progress, refused, errors = [], [], [], []
    duplicates = 0
    for m in scan.messages:
        try:
            if m.topic == wire.TRIAL_TOPIC:
                t = wire.decode_trial(m.data)
                if t.trial_id in seen:
                    duplicates += 1
                    continue
                seen.add(t.trial_id)
                trials.append(t)
            elif m.topic == wire.POLICY_TOPIC:
                policies.append(wire.decode_policy(m.data))
            elif m.topic == wire.PROGRESS_TOPIC:
                progress.append(wire.decode_progress(m.data))
            elif m.topic == wire.REFUSED_TOPIC:
                refused.append(wire.decode_refused(m.data))
        except wire.WireError as exc:
            errors.append(f"{m.topic} @ {m.log_time_ns}: {exc}")
    testbed = scan.metadata.get("isps", {}).get("testbed")
    if testbed is None and trials:
        testbed = trials[0].testbed
    try:
        options = json.loads(scan.metadata.get("isps", {}).get("testbed_options", "{}"))
    except ValueError:
        options = {}
        errors.append("isps metadata: testbed_options is not JSON; ignored")
    if scan.complete:
        msg = f"{Path(path).name}: complete bag, {len(trials)} trials, {len(policies)} policies"
    elif scan.corrupt:
        msg = (f"{Path(path).name}: corrupt bag ({scan.stop_reason}); only the {len(trials)} trials before "
               f"byte {scan.end_offset} are readable, trials after it may be lost")
    else:
        msg = (f"{Path(path).name}: incomplete bag ({scan.stop_reason}); recovered {len(trials)} trials "
               f"up to the last complete one ({scan.end_offset} of {scan.file_size} bytes usable)")
    if duplicates:
        msg += f"; {duplicates} duplicate trial messages dropped"
    if errors:
        msg += f"; {len(errors)} undecodable messages skipped"
    return BagContents(Path(path), trials, policies, progress, refused, testbed, scan.complete,
                       len(trials), duplicates, errors, msg, scan.corrupt, options if isinstance(options, dict) else {})


def read_trials(path) -> BagContents:
    """The trials of a bag (complete or cut off); see :class:`BagContents` (``.trials``, ``.complete``...)."""
    return read_bag(path)


def read_policies(path) -> list[wire.PolicyAnnouncement]:
    """Every policy announcement recorded in a bag."""
    return read_bag(path).policies


def read_progress(path) -> list[dict[str, Any]]:
    """Every progress report recorded in a bag."""
    return read_bag(path).progress


def bag_testbed(path) -> str | None:
    """The testbed a bag was recorded for (``isps`` metadata record, else its first trial)."""
    scan = scan_mcap(path)
    tb = scan.metadata.get("isps", {}).get("testbed")
    if tb is not None:
        return tb
    for m in scan.messages:
        if m.topic == wire.TRIAL_TOPIC:
            try:
                return wire.decode_trial(m.data).testbed
            except wire.WireError:
                continue
    return None


def check_bag_testbed(path, expected: str) -> None:
    """Raise :class:`BagError` unless the bag was recorded for testbed ``expected``."""
    tb = bag_testbed(path)
    if tb != expected:
        raise BagError(f"bag {str(path)!r} is for testbed {tb!r}, expected {expected!r}")


# --------------------------------------------------------------------------------------
# Repair (like ``ros2 bag reindex``): a cut-off bag rewritten as a complete MCAP
# --------------------------------------------------------------------------------------


@dataclass
class RepairResult:
    """What :func:`repair_bag` did.

    Attributes
    ----------
    source : Path
        The bag read.
    output : Path or None
        The complete bag written (None: nothing written, the source was complete).
    kept : Path or None
        Where the original cut-off file was kept (in-place repair only).
    n_trials : int
        Trials in the output (every complete trial of the source).
    n_messages : int
        Messages copied.
    was_complete, corrupt : bool
        State of the source.
    message : str
        One line.
    """

    source: Path
    output: Path | None
    kept: Path | None
    n_trials: int
    n_messages: int
    was_complete: bool
    corrupt: bool
    message: str


def _free_name(path: Path) -> Path:
    if not path.exists():
        return path
    k = 1
    while path.with_name(f"{path.name}.{k}").exists():
        k += 1
    return path.with_name(f"{path.name}.{k}")


def repair_bag(src, dst=None, *, force: bool = False) -> RepairResult:
    """Rewrite a bag cut off by a crash as a complete MCAP (summary, indexes, footer).

    Every complete record of ``src`` is kept (:func:`scan_mcap`: every trial up to
    the last one written in full, with the policies, progress and refusals around
    them), with its original log time and bytes; the schemas, channels and
    metadata are written as :class:`BagWriter` writes them, plus ``repaired_from``
    and the original ``created_ns`` in the ``isps`` record.  ``ros2 bag``,
    Foxglove, ``rosbags`` and the ``mcap`` reader then open it.

    Parameters
    ----------
    src : str or Path
    dst : str or Path or None
        Output file (must not exist).  ``None`` repairs in place: the repaired bag
        takes ``src``'s name and the original is kept as ``<src>.cut`` (never
        deleted; ``.cut.1``, ... if that exists).  A complete ``src`` is left as it
        is unless ``force``.
    force : bool
        Rewrite even a complete bag.

    Raises
    ------
    MissingBagError, BagError
        ``src`` is missing or not MCAP; ``dst`` exists; ``src`` holds a topic this
        package does not know (not one of its bags).
    """
    src = Path(src)
    scan = scan_mcap(src)
    info = scan.metadata.get("isps", {})
    testbed = info.get("testbed")
    if testbed is None:
        for m in scan.messages:
            if m.topic == wire.TRIAL_TOPIC:
                try:
                    testbed = wire.decode_trial(m.data).testbed
                    break
                except wire.WireError:
                    continue
    unknown = sorted({m.topic for m in scan.messages if m.topic not in wire.TOPIC_TYPES})
    if unknown:
        raise BagError(f"{src}: topics {unknown} are not isps topics; this is not an isps_ros bag")
    if scan.complete and dst is None and not force:
        n = sum(1 for m in scan.messages if m.topic == wire.TRIAL_TOPIC)
        return RepairResult(src, None, None, n, len(scan.messages), True, False,
                            f"{src.name}: complete bag ({n} trial messages); nothing to repair")
    out = Path(dst) if dst is not None else src.with_name(src.name + ".repair.tmp")
    if dst is not None and out.exists():
        raise BagError(f"output bag {str(out)!r} already exists; a recording is never overwritten")
    meta = {"repaired_from": src.name}
    if "created_ns" in info:
        meta["created_ns"] = info["created_ns"]
    writer = BagWriter(out, testbed or "", sync=False, overwrite=dst is None, metadata=meta)
    n_trials = 0
    try:
        for m in scan.messages:
            writer.write(m.topic, m.data, m.log_time_ns)
            n_trials += m.topic == wire.TRIAL_TOPIC
    finally:
        writer.close()
    kept = None
    if dst is None:
        kept = _free_name(src.with_name(src.name + ".cut"))
        os.replace(src, kept)
        os.replace(out, src)
        _fsync_dir(src.parent)
        out = src
    else:
        _fsync_dir(out.parent)
    state = ("complete" if scan.complete else
             f"corrupt ({scan.stop_reason}; trials after byte {scan.end_offset} are lost)" if scan.corrupt else
             f"cut off ({scan.stop_reason})")
    msg = (f"{src.name}: {state}; wrote {out} as a complete bag with {n_trials} trial messages and "
           f"{len(scan.messages)} messages in all ({scan.end_offset} of {scan.file_size} bytes of the source used)"
           + (f"; the original is kept as {kept}" if kept else ""))
    return RepairResult(src, out, kept, n_trials, len(scan.messages), scan.complete, scan.corrupt, msg)


__all__ = [
    "BagWriter", "BagError", "MissingBagError", "BagContents", "ScanResult", "RawMessage",
    "read_bag", "read_trials", "read_policies", "read_progress", "scan_mcap",
    "bag_testbed", "check_bag_testbed", "full_message_definition", "message_definition_text",
    "type_hash", "qos_yaml", "EMBEDDED_DEFINITIONS", "RepairResult", "repair_bag",
]
