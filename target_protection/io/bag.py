"""rosbag2 (MCAP, CDR) recording and reading of runs, without ROS.

Writing: :class:`BagRecorder` makes a rosbag2 directory (``metadata.yaml`` version 9 + one ``.mcap``
with zstd chunks) that Jazzy's ``ros2 bag`` and Foxglove open: one connection per topic of
:mod:`target_protection.io.topics`, each with its offered QoS profile and its RIHS01 type hash.
:class:`RunRecorder` is the headless runner's ``on_tick`` hook that fills one from a run
(:func:`record_run` does both). rosbags writes no CRCs; on close the recorder seals the MCAP with the
chunk, data-section and summary CRC-32s, so that any later bit flip is detected.

Reading: :func:`read_log` turns a bag with our topics (ours, or one recorded with ``ros2 bag record``
on real drones plus a truth source) into the :class:`RunLog` the metrics read; :func:`read_inputs`
gives each Defender's inputs (odometry and scans, never its estimates); :func:`replay_offline` feeds
them to fresh :class:`DefenderBrain` s. Every way a bag can be unreadable — missing, truncated,
corrupt (CRCs are verified when present), or a ``metadata.yaml`` that disagrees with the storage —
raises :class:`BagError` with the reason. The MCAP files are walked and verified by the ``mcap``
reference reader (:func:`_scan_mcap` says what it leaves to us); their messages are read from the
data section alone, so a file without summary (an unindexed writer's) reads as well.

Time alignment (read_log, replay): the sample grid is the header stamps of ``/truth/target_ground``;
every other stream contributes, at each grid time, its latest message stamped at or before it and
not older than ``max_age_s`` (else NaN). A Defender is absent (phase ABSENT, NaN truth) from its
``removed:<ns>`` event on and wherever it has no truth pose. Replay delivers each Defender's inputs
in bag (receive) time order, odometry before the scans received with it, and steps the brain at each
odometry stamp after that tick's scans — the order of :func:`target_protection.sim.runner.run` — so a
bag recorded from a headless run replays to bit-identical estimates and gaps (given odometry whose
rotation survives the quaternion round trip, as without drift; see :mod:`~target_protection.io.messages`).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import re
import shutil
import struct
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path, PurePath
from types import TracebackType
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from numpy.typing import NDArray
from rosbags.interfaces import (
    Connection,
    Nodetype,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Writer, WriterError
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2.storage_mcap import McapWriter, decompress

from target_protection.analysis.consistency import consistency_sample
from target_protection.analysis.runlog import ABSENT, PHASE_CODE, RunLog, allocate, sample_defender
from target_protection.core.brain import DefenderBrain
from target_protection.core.params import DefenderParams
from target_protection.core.types import Command, Odometry, Phase, SensorScan
from target_protection.core.validation import ParameterError, from_mapping
from target_protection.io import topics as tp
from target_protection.io.messages import (
    NO_FRIENDLIES,
    NS_PER_S,
    ClockContent,
    Content,
    Messages,
    OdometryContent,
    PointContent,
    PoseContent,
    RosbagsTypes,
    TransformContent,
    TwistContent,
    as_vec3,
    command_contents,
    estimate_content,
    from_nanoseconds,
    gaps_content,
    moving_point_content,
    odometry_content,
    planar_body_content,
    pose_content,
    rotation_from_quaternion,
    to_nanoseconds,
    to_phase,
    to_transition,
    transform_content,
    yaw_from_quaternion,
)
from target_protection.sim.runner import RunResult, run
from target_protection.sim.scenario import Scenario
from target_protection.sim.world import EVENT_NAMES, World

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Columns = dict[str, NDArray[Any]]

FORMAT = "target_protection/1"
"""``custom_data`` tag of bags written here (with ``scenario``, ``seed``, ``defenders``, ``defender_params``)."""
_CUSTOM = "target_protection."
_INFINITE = (9223372036, 854775807)  # rmw's infinite duration, as rosbag2 writes it
_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_SIZE = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_CHUNK, _OP_METADATA, _OP_DATA_END = (
    0x01, 0x02, 0x03, 0x04, 0x06, 0x0C, 0x0F)
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_RECORD = struct.Struct("<BQ")


class BagError(Exception):
    """A bag that cannot be written or read: the message says which and why."""


# ---------------------------------------------------------------------------------------------- writing

def _qos(kind: tp.QosKind) -> Qos:
    profile = tp.QOS_PROFILES[kind]
    infinite = QosTime(*_INFINITE)
    return Qos(QosHistory[profile.history.upper()], profile.depth, QosReliability[profile.reliability.upper()],
               QosDurability[profile.durability.upper()], infinite, infinite, QosLiveliness.AUTOMATIC, infinite, False)


_MESSAGE_RECORD = struct.Struct("<BQHIQQ")  # opcode, length, channel id, sequence, log time, publish time
_CHUNK_BYTES = 2**20  # rosbags' chunk size


class _FastMcapWriter(McapWriter):
    """rosbags' MCAP storage writer with a batched message path (:meth:`write_many`: one struct call
    per record where the stock ``write`` makes seven small writes, the largest share of recording a
    run; same bytes), keeping each chunk's file offset and CRC for :func:`_seal_mcap`."""

    chunk_seals: list[tuple[int, int]]  # (file offset, CRC) of each chunk

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        super().__init__(path, compression)
        self.chunk_seals = []

    def write_many(self, messages: Sequence[tuple[int, int, bytes | memoryview]]) -> None:
        """Append (channel id, log time ns, CDR data) records, in order, as ``write`` would."""
        pack = _MESSAGE_RECORD.pack
        stats = self.channel_stats
        chunk = self.chunk
        for cid, timestamp, data in messages:
            stats[cid] += 1
            self.message_start_time = min(timestamp, self.message_start_time)
            self.message_end_time = max(timestamp, self.message_end_time)
            chunk.message_start_time = min(timestamp, chunk.message_start_time)
            chunk.message_end_time = max(timestamp, chunk.message_end_time)
            bio = chunk.bio
            chunk.msgs[cid].append((timestamp, bio.tell()))
            bio.write(pack(0x05, 22 + len(data), cid, 0, timestamp, timestamp))
            bio.write(data)
            if bio.tell() > _CHUNK_BYTES:
                self.close_chunk()
                chunk = self.chunk

    def close_chunk(self) -> None:
        # The CRC of the uncompressed records, for the seal (rosbags writes 0: "no CRC").
        self.chunk_seals.append((self.bio.tell(), zlib.crc32(self.chunk.bio.getbuffer())))
        super().close_chunk()


class _Writer(Writer):
    """rosbags' rosbag2 Writer with :class:`_FastMcapWriter` and a batched :meth:`write_many`.
    The files are byte-identical to the stock writer's (tested)."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _FastMcapWriter}  # noqa: RUF012

    def write_many(self, messages: Sequence[tuple[Connection, int, bytes | memoryview]]) -> None:
        """``write`` for each (connection, log time ns, data) of this writer's connections, in order."""
        storage = self.storage
        if not isinstance(storage, _FastMcapWriter) or self.compression_mode == CompressionMode.MESSAGE:
            for message in messages:
                self.write(*message)  # the stock path, with its checks and errors
            return
        counts = self.counts
        storage.write_many([(connection.id, timestamp, data) for connection, timestamp, data in messages])
        for connection, timestamp, _ in messages:
            counts[connection.id] += 1
            self.min_timestamp = min(timestamp, self.min_timestamp)
            self.max_timestamp = max(timestamp, self.max_timestamp)


_BATCH = 512  # messages buffered before they go to the writer


def remove_bag(path: str | Path) -> None:
    """Remove what is at ``path`` (a bag folder, or a file or symlink there), if anything: only that."""
    target = Path(path)
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        target.unlink()
    elif target.exists():
        shutil.rmtree(target)


class BagRecorder:
    """A rosbag2 directory being written with every topic of the table for ``defenders``.

    ``path`` must not exist, unless ``overwrite``: then whatever is at ``path`` (a previous bag folder)
    is removed just before the new bag is opened, after the arguments are checked. ``scenario_name``,
    ``seed`` and ``params`` (the Defenders' parameters, so
    that :func:`replay_offline` can rebuild the brains) go into ``custom_data``. Use as a context
    manager: the bag is closed and sealed on exit, also when an exception escapes (a crashed run
    leaves a readable partial bag). Times are integer nanoseconds of the bag clock (sim time here).
    """

    def __init__(self, path: str | Path, defenders: Sequence[str], scenario_name: str, seed: int, *,
                 params: DefenderParams | None = None, compress: bool = True, overwrite: bool = False) -> None:
        self.path = Path(path)
        names = list(defenders)
        try:
            for ns in names:
                tp.check_namespace(ns)
        except ValueError as error:
            raise BagError(str(error)) from None
        if len(set(names)) != len(names):
            raise BagError(f"Defender namespaces repeat: {names}")
        self.defenders = names
        self.types = RosbagsTypes()
        self.typestore = self.types.typestore
        self.messages = Messages(self.types)
        self._closed = False
        custom = {"format": FORMAT, "scenario": scenario_name, "seed": str(seed), "defenders": ",".join(names)}
        if params is not None:
            custom["defender_params"] = json.dumps(dataclasses.asdict(params))
        if overwrite:
            remove_bag(self.path)
        try:
            writer = _Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            if compress:
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            for key, value in custom.items():
                writer.set_custom_data(_CUSTOM + key, value)
            writer.open()
        except WriterError as error:
            raise BagError(f"cannot record to {self.path}: {error}") from None
        self._writer = writer
        self._connections: dict[str, tuple[Connection, str]] = {}
        self._frames: dict[str, tuple[str, str]] = {}
        for name, topic, ns in tp.bag_topics(names):
            connection = writer.add_connection(name, topic.type_name, typestore=self.typestore,
                                               offered_qos_profiles=[_qos(topic.qos)])
            self._connections[name] = (connection, topic.type_name)
            self._frames[name] = (tp.frame(topic.frame_id, ns), tp.frame(topic.child_frame_id, ns))
        self._serialize = self.typestore.serialize_cdr
        self._packers: dict[str, tuple[Connection, _Packer, type]] = {}  # topic → (connection, packer, content)
        self._pending: list[tuple[Connection, int, bytes | memoryview]] = []

    @property
    def topics(self) -> list[str]:
        """The absolute names of the bag's topics."""
        return list(self._connections)

    def write(self, topic: str, message: Any, time_ns: int) -> None:
        """Serialize (CDR) and write a message object of rosbags' classes (``self.messages`` builds them)."""
        connection, type_name = self._connection(topic)
        self._emit(connection, time_ns, self._serialize(message, type_name))

    def write_content(self, topic: str, content: Content, time_ns: int) -> None:
        """Write the message of ``content`` with the topic's frames (the fast path: struct-packed CDR,
        checked byte for byte against rosbags' serializer on the topic's first message)."""
        fast = self._packers.get(topic)
        if fast is not None and type(content) is fast[2] and not self._closed:
            self._emit(fast[0], time_ns, fast[1].pack(content))
            return
        connection, type_name = self._connection(topic)
        expected = _CONTENTS.get(type_name)
        if type(content) is not expected:
            raise BagError(f"{topic} ({type_name}) takes a {getattr(expected, '__name__', 'message object')}, "
                           f"not a {type(content).__name__}")
        frame_id, child_frame_id = self._frames[topic]
        data = bytes(self._serialize(_materialize(self.messages, type_name, content, frame_id, child_frame_id),
                                     type_name))
        packer = _Packer(self.typestore, type_name, data)
        if packer.pack(content) != data:
            raise AssertionError(f"{topic}: struct packing disagrees with rosbags' CDR serializer")
        self._packers[topic] = (connection, packer, expected)
        self._emit(connection, time_ns, data)

    def write_raw(self, topic: str, data: bytes | memoryview, time_ns: int) -> None:
        """Write an already serialized CDR message (as a ROS subscription delivers it)."""
        if len(data) < 4 or bytes(data[:2]) not in (b"\x00\x00", b"\x00\x01"):
            raise BagError(f"{topic}: not a CDR message (no CDR encapsulation header)")
        self._emit(self._connection(topic)[0], time_ns, data)

    def _emit(self, connection: Connection, time_ns: int, data: bytes | memoryview) -> None:
        pending = self._pending
        pending.append((connection, time_ns, data))
        if len(pending) >= _BATCH:
            self._writer.write_many(pending)
            pending.clear()

    def _connection(self, topic: str) -> tuple[Any, str]:
        if self._closed:
            raise BagError(f"{self.path}: the bag is closed")
        entry = self._connections.get(topic)
        if entry is None:
            raise BagError(f"{topic!r} is not a topic of this bag (see target_protection.io.topics)")
        return entry

    def close(self) -> None:
        """Write metadata.yaml, the MCAP summary and its CRCs (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._writer.write_many(self._pending)
        self._pending.clear()
        storage = self._writer.storage
        assert isinstance(storage, _FastMcapWriter)
        self._writer.close()
        _seal_mcap(storage.path, storage.chunk_seals)

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


_TOPIC_KEYS = {
    "odom": tp.ODOM, "ground": tp.SENSING_TARGET_GROUND, "intruder": tp.SENSING_INTRUDER,
    "friendlies": tp.SENSING_FRIENDLIES, "cmd_position": tp.CMD_POSITION, "cmd_velocity": tp.CMD_VELOCITY,
    "est_ground": tp.ESTIMATE_TARGET_GROUND, "est_intruder": tp.ESTIMATE_INTRUDER, "gaps": tp.ESTIMATE_PHASE_GAPS,
    "phase": tp.MISSION_PHASE, "transition": tp.MISSION_TRANSITION, "truth_pose": tp.TRUTH_POSE,
    "truth_odom": tp.TRUTH_ODOM_FROM_WORLD,
}


class RunRecorder:
    """The headless runner's ``on_tick(world, brains[, commands])`` hook writing a run into a bag.

    Per tick (100 Hz): ``/clock``, the truth (Target 1, Target 2 while present, every active
    Defender's pose and odom_from_world, new events) and, per active Defender, its odometry, the
    scans delivered this tick (10 Hz; the three sensing topics with the capture stamp, received
    now), its command (when ``commands`` are given), its estimates (once its filters started), its
    gaps, its phase when it changes and its new transitions. :meth:`finish` records the events of
    the final step and the outcome, which happen after the last ``on_tick``.
    """

    def __init__(self, recorder: BagRecorder) -> None:
        self.recorder = recorder
        self._messages = recorder.messages
        self._world: World | None = None
        self._events = 0
        self._phases: dict[str, Phase] = {}
        self._transitions: dict[str, int] = {}
        self._names = {ns: {key: tp.topic_name(topic, ns) for key, topic in _TOPIC_KEYS.items()}
                       for ns in recorder.defenders}
        self._index: dict[str, int] = {}

    def __call__(self, world: World, brains: Mapping[str, DefenderBrain],
                 commands: Mapping[str, Command] | None = None) -> None:
        if self._world is None:
            unknown = sorted(set(world.defender_names) - set(self._names))
            if unknown:
                raise BagError(f"the bag was opened for {sorted(self._names)}, the world also has {unknown}")
            self._world = world
            self._index = {name: i for i, name in enumerate(world.defender_names)}
        elif world is not self._world:
            raise BagError("a RunRecorder records one run: got a second World")
        write = self.recorder.write_content
        t = world.t
        now = to_nanoseconds(t)
        truth = world.truth
        write(tp.CLOCK_TOPIC.name, ClockContent(t), now)
        write(tp.TRUTH_TARGET_GROUND.name, planar_body_content(t, truth.ground_position, truth.ground_heading,
                                                               truth.ground_speed, truth.ground_yaw_rate), now)
        if truth.intruder_present:
            write(tp.TRUTH_INTRUDER.name, moving_point_content(t, truth.intruder_position, truth.intruder_velocity),
                  now)
        self._write_events(world, now)
        positions, transforms = truth.defender_positions.tolist(), truth.odom_from_world.tolist()
        for name in world.active_defenders():
            i = self._index[name]
            topic = self._names[name]
            odometry = world.odometry(name)
            transform = transforms[i]
            R = odometry.rotation
            body_yaw = math.atan2(float(R[1, 0]), float(R[0, 0])) - transform[3]
            write(topic["truth_pose"], pose_content(t, positions[i], body_yaw), now)
            write(topic["truth_odom"], transform_content(t, transform), now)
            write(topic["odom"], odometry_content(odometry), now)
            for scan in world.scans(name):
                if scan.target_ground is not None:
                    write(topic["ground"], PointContent(scan.stamp, as_vec3(scan.target_ground)), now)
                if scan.intruder is not None:
                    write(topic["intruder"], PointContent(scan.stamp, as_vec3(scan.intruder)), now)
                self.recorder.write(topic["friendlies"], self._messages.pose_array(
                    scan.stamp, scan.friendlies, tp.frame(tp.SENSING_FRIENDLIES.frame_id, name)), now)
            command = None if commands is None else commands.get(name)
            if command is not None:
                position, velocity = command_contents(command)
                write(topic["cmd_position"], position, now)
                write(topic["cmd_velocity"], velocity, now)
            self._write_brain(name, brains[name], t, now)

    def _write_brain(self, name: str, brain: DefenderBrain, t: float, now: int) -> None:
        rec = self.recorder
        topic = self._names[name]
        tele = brain.telemetry(t)
        if tele.target_ground is not None:
            rec.write_content(topic["est_ground"], estimate_content(tele.target_ground), now)
        if tele.intruder is not None:
            rec.write_content(topic["est_intruder"], estimate_content(tele.intruder), now)
        rec.write_content(topic["gaps"], gaps_content(t, tele.gaps, tele.n_neighbours), now)
        if self._phases.get(name) is not tele.phase:
            self._phases[name] = tele.phase
            rec.write(topic["phase"], self._messages.phase(tele.phase), now)
        transitions = brain.mission.transitions
        for transition in transitions[self._transitions.get(name, 0):]:
            rec.write(topic["transition"], self._messages.transition(transition), now)
        self._transitions[name] = len(transitions)

    def _write_events(self, world: World, now: int) -> None:
        for t, event in world.event_log[self._events:]:
            document: dict[str, Any] = {"event": event, "t": t}
            if event == "intercept" and world.intercepted_by is not None:
                document["defender"] = world.intercepted_by
            self.recorder.write(tp.TRUTH_EVENTS.name, self._messages.string(json.dumps(document)), now)
        self._events = len(world.event_log)

    def finish(self) -> None:
        """Record the last step's events and the outcome (``timeout`` if the run stopped without one,
        as the runner reports it). Call once, after the run."""
        world = self._world
        if world is None:
            raise BagError("RunRecorder.finish before any tick")
        now = to_nanoseconds(world.t)
        self._write_events(world, now)
        document: dict[str, Any] = {"event": "outcome", "outcome": world.outcome or "timeout", "t": world.t}
        if world.intercepted_by is not None:
            document["defender"] = world.intercepted_by
        self.recorder.write(tp.TRUTH_EVENTS.name, self._messages.string(json.dumps(document)), now)


def record_run(path: str | Path, scenario: Scenario, seed: int, *, overwrite: bool = False) -> RunResult:
    """Run ``scenario`` headless with ``seed``, recording it into a new bag at ``path`` (``overwrite``:
    replacing a previous one there, see :class:`BagRecorder`)."""
    with BagRecorder(path, scenario.defender_names, scenario.name, seed, params=scenario.defender,
                     overwrite=overwrite) as bag:
        hook = RunRecorder(bag)
        result = run(scenario, seed, on_tick=hook)
        hook.finish()
    return result


_CONTENTS: dict[str, type] = {
    tp.ODOMETRY: OdometryContent, tp.POSE_STAMPED: PoseContent, tp.TWIST_STAMPED: TwistContent,
    tp.POINT_STAMPED: PointContent, tp.VECTOR3_STAMPED: PointContent, tp.TRANSFORM_STAMPED: TransformContent,
    tp.CLOCK: ClockContent,
}
"""The content type of each fixed-layout message type."""


def _materialize(messages: Messages, type_name: str, content: Any, frame_id: str, child_frame_id: str) -> Any:
    """The message object of a content (the reference the packer is checked against)."""
    builders: dict[str, Callable[[], Any]] = {
        tp.ODOMETRY: lambda: messages.nav_odometry(content, frame_id, child_frame_id),
        tp.POSE_STAMPED: lambda: messages.pose_stamped(content, frame_id),
        tp.TWIST_STAMPED: lambda: messages.twist_stamped(content, frame_id),
        tp.POINT_STAMPED: lambda: messages.point_stamped(content, frame_id),
        tp.VECTOR3_STAMPED: lambda: messages.vector3_stamped(content, frame_id),
        tp.TRANSFORM_STAMPED: lambda: messages.transform_stamped(content, frame_id, child_frame_id),
        tp.CLOCK: lambda: messages.clock(content.stamp),
    }
    return builders[type_name]()


_STRUCT_CODES = {"f8": "d", "f4": "f", "i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "i8": "q",
                 "u8": "Q"}


class _Packer:
    """CDR serialization of one topic's messages with one ``struct`` call, for types whose header
    stamp comes first and whose strings (frame ids) all precede the numbers: the constant bytes of a
    sample (encapsulation, frame ids, padding) are kept, the numbers of a content packed around them.
    _VariableLayoutError for any other layout."""

    def __init__(self, typestore: Any, type_name: str, sample: bytes) -> None:
        layout = _layout(typestore, type_name, sample)
        numbers = [(offset, fmt) for name, fmt, offset in zip(layout.names, layout.formats, layout.offsets,
                                                              strict=True) if name not in layout.markers]
        if len(numbers) < 2 or numbers[0][0] != 4 or numbers[1][0] != 8:
            raise _VariableLayoutError(f"{type_name}: not a stamp-first layout")
        codes = ["4s", _STRUCT_CODES[numbers[0][1][1:]], _STRUCT_CODES[numbers[1][1][1:]]]
        middle_end = numbers[2][0] if len(numbers) > 2 else len(sample)
        self._head, self._middle = sample[:4], sample[12:middle_end]
        codes.append(f"{len(self._middle)}s")
        pos = middle_end
        for offset, fmt in numbers[2:]:
            dtype, shape = (fmt, (1,)) if isinstance(fmt, str) else fmt
            if any(sample[pos:offset]):
                raise _VariableLayoutError(f"{type_name}: constant bytes among the numbers")
            codes.append(f"{offset - pos}x{shape[0]}{_STRUCT_CODES[dtype[1:]]}")
            pos = offset + int(dtype[2]) * shape[0]
        if any(sample[pos:]):
            raise _VariableLayoutError(f"{type_name}: constant bytes after the numbers")
        codes.append(f"{len(sample) - pos}x")
        self._struct = struct.Struct(("<" if sample[1] else ">") + "".join(codes))

    def pack(self, content: Content) -> bytes:
        sec, nanosec = divmod(round(content[0] * 1e9), NS_PER_S)  # a NaN or infinite stamp raises here
        return self._struct.pack(self._head, sec, nanosec, self._middle, *chain.from_iterable(content[1:]))


# ---------------------------------------------------------------------------------------------- MCAP integrity

def _seal_mcap(path: Path, chunks: Sequence[tuple[int, int]]) -> None:
    """Write the chunk CRC-32s (given with each chunk's file offset), the data section's and the
    summary's into an MCAP that rosbags wrote without them (its summary follows DataEnd directly)."""
    data = bytearray(path.read_bytes())
    footer = len(data) - len(_MAGIC) - _FOOTER_SIZE
    (summary_start,) = _U64.unpack_from(data, footer + 9)
    data_end = summary_start - 13  # DataEnd: opcode, length, data_section_crc
    if data[footer] != _OP_FOOTER or data[data_end] != _OP_DATA_END or any(data[at] != _OP_CHUNK for at, _ in chunks):
        raise AssertionError(f"{path}: not the layout rosbags writes")
    for at, crc in chunks:
        _U32.pack_into(data, at + 9 + 24, crc)  # after message start/end times and uncompressed size
    _U32.pack_into(data, data_end + 9, zlib.crc32(memoryview(data)[:data_end]))
    _U32.pack_into(data, footer + 25, zlib.crc32(memoryview(data)[summary_start:footer + 25]))
    path.write_bytes(data)


_MESSAGE_HEAD = struct.Struct("<HIQ")  # channel id, sequence, log time
_U16 = struct.Struct("<H")


def _string(data: bytes, pos: int) -> tuple[str, int]:
    (length,) = _U32.unpack_from(data, pos)
    end = pos + 4 + length
    if end > len(data):
        raise struct.error("string past the end of its record")
    return data[pos + 4:end].decode(), end


class _Scan:
    """What one pass over a bag's MCAP files collects: channels, messages of the wanted topics (in
    file order), message counts per topic and the time span."""

    def __init__(self, streams: Mapping[str, _Stream]) -> None:
        self.streams = streams
        self.counts: dict[str, int] = {}
        self.types: dict[str, str] = {}  # topic → message type of its channel
        self.order = 0  # running index of every message, in file order
        self.first = self.last = -1  # log time span (ns)
        self._schemas: dict[int, str] = {}
        self._channels: dict[int, tuple[str, _Stream | None]] = {}

    def start_file(self) -> None:
        """Channel and schema ids are per file."""
        self._schemas, self._channels = {}, {}

    def schema(self, sid: int, name: str) -> None:
        self._schemas[sid] = name

    def channel(self, cid: int, sid: int, topic: str, encoding: str) -> None:
        type_name = self._schemas.get(sid)
        if type_name is None or encoding != "cdr":
            raise BagError(f"channel {topic}: schema {sid} unknown or encoding {encoding!r} is not cdr")
        if self.types.setdefault(topic, type_name) != type_name:
            raise BagError(f"topic {topic} carries two types, {self.types[topic]} and {type_name}")
        self.counts.setdefault(topic, 0)
        self._channels[cid] = (topic, self.streams.get(topic))

    def message(self, cid: int, received: int, data: bytes) -> None:
        """A message outside chunks (MCAP writers that do not chunk)."""
        entry = self._channels.get(cid)
        if entry is None:
            raise BagError(f"corrupt MCAP: a message on channel {cid}, which has no channel record")
        topic, stream = entry
        self.counts[topic] += 1
        if stream is not None:
            stream.received.append(received)
            stream.order.append(self.order)
            stream.data.append(data)
        self.order += 1
        self.span(received, received)

    def records(self, data: bytes) -> None:
        """The schema, channel and message records of one (decompressed, verified) chunk.

        Hand-unpacked: the reference reader's own chunk parsing builds a record object per message,
        6x slower than this loop on our bags (where messages are most of the reading time)."""
        record, head = _RECORD.unpack_from, _MESSAGE_HEAD.unpack_from
        counts, channels = self.counts, self._channels
        pos, stop = 0, len(data)
        while pos < stop:
            op, length = record(data, pos)
            end = pos + 9 + length
            if end > stop:
                raise BagError(f"corrupt MCAP: a record at byte {pos} runs past its chunk")
            if op == 0x05:
                if length < 22:
                    raise BagError(f"corrupt MCAP: message record of {length} bytes")
                cid, _, received = head(data, pos + 9)
                entry = channels.get(cid)
                if entry is None:
                    raise BagError(f"corrupt MCAP: a message on channel {cid}, which has no channel record")
                topic, stream = entry
                counts[topic] += 1
                if stream is not None:
                    stream.received.append(received)
                    stream.order.append(self.order)
                    stream.data.append(data[pos + 31:end])
                self.order += 1
            elif op == _OP_SCHEMA:
                (sid,) = _U16.unpack_from(data, pos + 9)
                self.schema(sid, _string(data, pos + 11)[0])
            elif op == _OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", data, pos + 9)
                topic, at = _string(data, pos + 13)
                self.channel(cid, sid, topic, _string(data, at)[0])
            pos = end

    def span(self, first: int, last: int) -> None:
        """Widen the log time span to [first, last] ns (from chunk headers or a single message)."""
        self.first = first if self.first < 0 else min(self.first, first)
        self.last = max(self.last, last)


class _StreamReader(StreamReader):
    """The reference stream reader, skipping MessageIndex records unparsed (their bytes still enter
    the data-section CRC): messages are read from the chunks, and parsing the index entry by entry
    was 70 % of the reading time. (Should mcap rename this hook, the override only stops saving time.)"""

    def _read_record(self, opcode: int, length: int) -> McapRecord | None:
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


def _scan_mcap(path: Path, scan: _Scan) -> str | None:
    """Verify one MCAP file while collecting its messages into ``scan``; its embedded rosbag2
    metadata (YAML text), if any.

    The reference reader (``mcap``) walks the records, checks the magic at both ends and verifies
    the data section's CRC; each chunk is decompressed and checked against its CRC by rosbags'
    ``decompress``. Neither library checks the summary's CRC, nor that DataEnd came and that nothing
    follows the closing magic: that is done here (the summary is what other tools index the file by).
    """
    try:
        data = path.read_bytes()
    except OSError as error:
        raise BagError(f"cannot read {path}: {error.strerror}") from None
    scan.start_file()
    try:
        return _read_mcap(data, scan)
    except BagError as error:
        raise BagError(f"{path.name}: {error}") from None


def _read_mcap(data: bytes, scan: _Scan) -> str | None:
    """:func:`_scan_mcap` of the file's bytes; the libraries' exceptions as BagError."""
    stream = io.BytesIO(data)
    reader = _StreamReader(stream, emit_chunks=True, validate_crcs=True, record_size_limit=len(data))
    embedded = None
    data_ended = footer_seen = False
    try:
        for index, record in enumerate(reader.records):
            if index == 0 and not isinstance(record, Header):
                raise BagError("corrupt MCAP: no header record")
            if isinstance(record, Footer):
                footer_seen = True
                if not data_ended:
                    raise BagError("corrupt MCAP: no DataEnd record")
                covered = memoryview(data)[record.summary_start:stream.tell() - 4]  # up to the CRC itself
                if record.summary_start and record.summary_crc and zlib.crc32(covered) != record.summary_crc:
                    raise BagError("corrupt MCAP: the summary fails its CRC")
            elif data_ended:
                continue  # the summary repeats what the data section holds
            elif isinstance(record, Chunk):
                try:
                    records = decompress(record.data, record.compression, record.uncompressed_size,
                                         record.uncompressed_crc)
                except Exception as error:  # rosbags' ReaderError (size, CRC), or the decompressor's own
                    raise BagError(f"corrupt MCAP chunk: {error}") from None
                before = scan.order
                scan.records(records)
                if scan.order > before:
                    scan.span(record.message_start_time, record.message_end_time)
            elif isinstance(record, Schema):
                scan.schema(record.id, record.name)
            elif isinstance(record, Channel):
                scan.channel(record.id, record.schema_id, record.topic, record.message_encoding)
            elif isinstance(record, Message):
                scan.message(record.channel_id, record.log_time, record.data)
            elif isinstance(record, Metadata) and record.name == "rosbag2":
                embedded = record.metadata.get("serialized_metadata")
            elif isinstance(record, DataEnd):
                data_ended = True
    except InvalidMagic:
        raise BagError("truncated: the MCAP ends without its closing magic" if footer_seen
                       else "not an MCAP file (no MCAP magic at its start)") from None
    except EndOfFile:
        raise BagError("truncated: the MCAP ends inside a record (cut, or never closed)") from None
    except CRCValidationError:
        raise BagError("corrupt MCAP: the data section fails its CRC") from None
    except (McapError, struct.error, ValueError) as error:  # a corrupt length, string or opcode
        raise BagError(f"corrupt MCAP: {error}") from None
    if stream.tell() != len(data):
        raise BagError("corrupt MCAP: data after its closing magic")
    return embedded


# ---------------------------------------------------------------------------------------------- CDR columns

_BASE_DTYPES = {"bool": "u1", "byte": "u1", "char": "u1", "int8": "i1", "uint8": "u1", "int16": "i2",
                "uint16": "u2", "int32": "i4", "uint32": "u4", "int64": "i8", "uint64": "u8",
                "float32": "f4", "float64": "f8"}


class _VariableLayoutError(Exception):
    """A message type with sequences: no fixed layout."""


@dataclass
class _Layout:
    """Byte layout of one CDR message with fixed-length strings: a numpy record dtype over the whole
    message, plus the string lengths (and encapsulation header) every message of it must share."""

    names: list[str] = field(default_factory=list)
    formats: list[Any] = field(default_factory=list)
    offsets: list[int] = field(default_factory=list)
    markers: dict[str, int] = field(default_factory=dict)  # field name → required value
    dtype: np.dtype[Any] | None = None


def _layout(typestore: Any, type_name: str, sample: bytes) -> _Layout:
    endian = "<" if sample[1] else ">"
    u32 = struct.Struct(endian + "I")
    layout = _Layout()

    def add(name: str, fmt: Any, offset: int) -> None:
        layout.names.append(name)
        layout.formats.append(fmt)
        layout.offsets.append(offset)

    def walk(type_name: str, pos: int, prefix: str) -> int:
        for name, (node, desc) in typestore.fielddefs[type_name][1]:
            path = prefix + name
            if node == Nodetype.NAME:
                pos = walk(desc, pos, path + ".")
            elif node == Nodetype.BASE and desc[0] == "string":
                pos += -pos % 4
                (length,) = u32.unpack_from(sample, 4 + pos)
                add(path + "#length", endian + "u4", 4 + pos)
                layout.markers[path + "#length"] = length
                pos += 4 + length
            elif node == Nodetype.BASE and desc[0] in _BASE_DTYPES:
                code = _BASE_DTYPES[desc[0]]
                size = int(code[1])
                pos += -pos % size
                add(path, endian + code, 4 + pos)
                pos += size
            elif node == Nodetype.ARRAY and desc[0][0] == Nodetype.BASE and desc[0][1][0] in _BASE_DTYPES:
                code = _BASE_DTYPES[desc[0][1][0]]
                size = int(code[1])
                pos += -pos % size
                add(path, (endian + code, (desc[1],)), 4 + pos)
                pos += size * desc[1]
            else:
                raise _VariableLayoutError(type_name)
        return pos

    end = 4 + walk(type_name, 0, "")
    if not end <= len(sample) <= end + 3:  # CDR may pad the end to 4 bytes
        raise struct.error(f"{type_name}: message size {len(sample)} does not match its layout ({end} bytes)")
    add("#encapsulation", "u1", 1)
    layout.markers["#encapsulation"] = sample[1]
    layout.dtype = np.dtype({"names": layout.names, "formats": layout.formats, "offsets": layout.offsets,
                             "itemsize": len(sample)})
    return layout


def _columns(typestore: Any, type_name: str, raws: Sequence[bytes]) -> Columns:
    """Every numeric field of a fixed-layout message type as a column (dotted field names), decoded
    at once with numpy. Messages whose strings differ in length are decoded in groups."""
    n = len(raws)
    out: Columns = {}
    pending = np.arange(n)
    sizes = np.fromiter((len(raw) for raw in raws), dtype=np.int64, count=n)
    while len(pending):
        layout = _layout(typestore, type_name, raws[int(pending[0])])
        assert layout.dtype is not None
        same = pending[sizes[pending] == layout.dtype.itemsize]
        table = np.frombuffer(b"".join([raws[i] for i in same.tolist()]), dtype=layout.dtype)
        keep = np.ones(len(same), dtype=bool)
        for name, value in layout.markers.items():
            keep &= table[name] == value
        taken = same[keep]
        for name in layout.names:
            if name not in layout.markers:
                column = table[name][keep]
                if name not in out:
                    out[name] = np.zeros((n, *column.shape[1:]), dtype=column.dtype.newbyteorder("="))
                out[name][taken] = column
        pending = np.setdiff1d(pending, taken, assume_unique=True)
    return out


# ---------------------------------------------------------------------------------------------- reading

@dataclass
class _Stream:
    """Raw messages of one topic in bag order: receive times (ns), global order, CDR bytes."""

    type_name: str
    received: list[int] = field(default_factory=list)
    order: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)


@dataclass
class _Bag:
    path: Path
    custom: dict[str, str]
    defenders: list[str]
    streams: dict[str, _Stream]
    typestore: Any

    def stream(self, topic: tp.Topic, ns: str = "") -> _Stream | None:
        return self.streams.get(tp.topic_name(topic, ns))

    def columns(self, topic: tp.Topic, ns: str = "") -> tuple[IntArray, Columns] | None:
        """(header stamps ns, columns) of a fixed-layout topic, in bag order; None if absent or empty."""
        stream = self.stream(topic, ns)
        if stream is None or not stream.data:
            return None
        name = tp.topic_name(topic, ns)
        try:
            columns = _columns(self.typestore, stream.type_name, stream.data)
            stamps = columns["header.stamp.sec"].astype(np.int64) * NS_PER_S + columns["header.stamp.nanosec"]
        except (struct.error, ValueError, KeyError, IndexError, _VariableLayoutError) as error:
            raise BagError(f"{self.path}: cannot decode {name}: {error}") from None
        return stamps, columns

    def objects(self, topic: tp.Topic, ns: str = "") -> list[Any]:
        """The messages of a topic as rosbags objects, in bag order."""
        stream = self.stream(topic, ns)
        if stream is None:
            return []
        try:
            return [self.typestore.deserialize_cdr(raw, stream.type_name) for raw in stream.data]
        except Exception as error:  # rosbags' SerdeError, or struct errors from its generated code
            raise BagError(f"{self.path}: cannot decode {tp.topic_name(topic, ns)}: {error}") from None


def _natural(name: str) -> list[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


@dataclass
class _Metadata:
    """What we use of metadata.yaml."""

    files: list[Path]
    topics: dict[str, tuple[str, int, str]]  # name → (type, message count, type hash)
    message_count: int
    start: int  # ns
    duration: int  # ns
    custom: dict[str, str]


def _read_metadata(bag: Path) -> _Metadata:
    import yaml

    try:
        document = yaml.load((bag / "metadata.yaml").read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise BagError(f"metadata.yaml is unreadable: {error}") from None
    try:
        info = document["rosbag2_bagfile_information"]
        version = int(info["version"])
        if not 4 <= version <= 9:
            raise BagError(f"metadata.yaml version {version} is not a rosbag2 version read here (4 to 9)")
        if info["storage_identifier"] != "mcap":
            raise BagError(f"storage {info['storage_identifier']!r}: only MCAP is read here "
                           "(convert with `ros2 bag convert`)")
        if str(info.get("compression_mode") or "").lower() not in ("", "none"):
            raise BagError(f"compression mode {info['compression_mode']!r}: only uncompressed files are read here "
                           "(MCAP's own chunk compression is fine)")
        files = [bag / PurePath(str(name)).name for name in info["relative_file_paths"]]
        topics: dict[str, tuple[str, int, str]] = {}
        for entry in info["topics_with_message_count"]:
            meta = entry["topic_metadata"]
            if meta.get("serialization_format", "cdr") != "cdr":
                raise BagError(f"{meta['name']}: serialization {meta['serialization_format']!r} is not cdr")
            name, type_name, count = str(meta["name"]), str(meta["type"]), int(entry["message_count"])
            previous = topics.get(name)
            if previous is not None and previous[0] != type_name:
                raise BagError(f"metadata.yaml lists {name} with two types")
            topics[name] = (type_name, count + (previous[1] if previous else 0),
                            str(meta.get("type_description_hash") or ""))
        custom = info.get("custom_data") or {}
        metadata = _Metadata(files, topics, int(info["message_count"]), int(info["starting_time"]
                             ["nanoseconds_since_epoch"]), int(info["duration"]["nanoseconds"]),
                             {str(k): str(v) for k, v in dict(custom).items()})
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise BagError(f"metadata.yaml is malformed ({type(error).__name__}: {error})") from None
    missing = [path.name for path in metadata.files if not path.is_file()]
    if missing or not metadata.files:
        raise BagError(f"metadata.yaml lists storage files that are missing: {missing or 'none listed'}")
    return metadata


def _open_bag(path: str | Path, wanted: Callable[[tp.Topic], bool]) -> _Bag:
    """Open and verify a bag and read the messages of the wanted topics of our table.

    One pass over each MCAP file verifies its structure and CRCs and collects the messages (in file
    order); metadata.yaml must agree with what the files hold. BagError on any failure.
    """
    bag_path = Path(path)
    if not bag_path.exists():
        raise BagError(f"{bag_path}: no such bag")
    if not bag_path.is_dir() or not (bag_path / "metadata.yaml").is_file():
        raise BagError(f"{bag_path}: not a rosbag2 directory (expected a folder with metadata.yaml)")
    typestore = RosbagsTypes().typestore
    try:
        metadata = _read_metadata(bag_path)
        streams: dict[str, _Stream] = {}
        namespaces: set[str] = set()
        for name, (type_name, _, digest) in metadata.topics.items():
            if digest and type_name in typestore.fielddefs and digest != typestore.hash_rihs01(type_name):
                raise BagError(f"{name}: type hash {digest} is not that of {type_name} "
                               f"({typestore.hash_rihs01(type_name)}): another message definition")
            found = tp.classify(name)
            if found is None:
                continue
            ns, topic = found
            if type_name != topic.type_name:
                raise BagError(f"topic {name} has type {type_name}, expected {topic.type_name}")
            if ns:
                namespaces.add(ns)
            if wanted(topic):
                streams[name] = _Stream(topic.type_name)
        scan = _Scan(streams)
        embedded = None
        for file in metadata.files:
            text = _scan_mcap(file, scan)
            embedded = embedded if embedded is not None else text
        _check_consistency(metadata, scan)
        if embedded is not None:
            _check_embedded(embedded, metadata.custom)
    except BagError as error:
        raise BagError(f"{bag_path}: {error}") from None
    return _Bag(bag_path, metadata.custom, sorted(namespaces, key=_natural), streams, typestore)


def _check_consistency(metadata: _Metadata, scan: _Scan) -> None:
    """metadata.yaml's topics, types, message counts and time span must be the storage's."""
    for topic in sorted(metadata.topics.keys() | scan.counts.keys()):
        type_name, declared, _ = metadata.topics.get(topic, ("", 0, ""))
        held = scan.counts.get(topic, 0)
        if declared != held:
            raise BagError(f"metadata.yaml declares {declared} messages on {topic}, the storage holds {held}")
        if topic in scan.types and type_name and scan.types[topic] != type_name:
            raise BagError(f"metadata.yaml gives {topic} type {type_name}, the storage {scan.types[topic]}")
    total = sum(scan.counts.values())
    if metadata.message_count != total:
        raise BagError(f"metadata.yaml declares {metadata.message_count} messages, the storage holds {total}")
    if total and (metadata.start, metadata.duration) != (scan.first, scan.last - scan.first):
        raise BagError(f"metadata.yaml's starting_time and duration ({metadata.start}, {metadata.duration} ns) "
                       f"are not the storage's ({scan.first}, {scan.last - scan.first} ns)")


def _check_embedded(text: str, custom: Mapping[str, str]) -> None:
    """The rosbag2 metadata copy inside the MCAP (written with the data, covered by its CRC) must
    carry the same custom_data as metadata.yaml (scenario, seed and parameters come from there)."""
    import yaml

    try:
        document = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as error:
        raise BagError(f"the metadata inside the MCAP is not YAML: {error}") from None
    embedded = document.get("custom_data") if isinstance(document, dict) else None
    if embedded is not None and {str(k): str(v) for k, v in dict(embedded).items()} != dict(custom):
        raise BagError("metadata.yaml's custom_data disagrees with the copy inside the MCAP")


# ---------------------------------------------------------------------------------------------- alignment

def _latest(grid: IntArray, stamps: IntArray, max_age_ns: int | None) -> NDArray[np.intp]:
    """Per grid time, the index of the latest of the (ascending) ``stamps`` at or before it and at most
    ``max_age_ns`` older; -1 where there is none."""
    if not len(stamps):
        return np.full(len(grid), -1, dtype=np.intp)
    idx = np.searchsorted(stamps, grid, side="right") - 1
    if max_age_ns is not None:
        idx = np.where((idx >= 0) & (grid - stamps[np.maximum(idx, 0)] <= max_age_ns), idx, -1)
    return idx


def _aligned(grid: IntArray, stamps: IntArray, values: NDArray[Any], max_age_ns: int | None, fill: Any) -> NDArray[Any]:
    """``values`` (in stamp order or not) at each grid time: the latest at or before it, else ``fill``."""
    order = np.argsort(stamps, kind="stable")
    idx = _latest(grid, stamps[order], max_age_ns)
    out = np.asarray(values)[order][np.maximum(idx, 0)]
    out[idx < 0] = fill
    return out


@dataclass
class _Truth:
    grid: IntArray
    ground_position: FloatArray
    ground_heading: FloatArray
    ground_speed: FloatArray
    ground_yaw_rate: FloatArray
    intruder_position: FloatArray
    intruder_velocity: FloatArray
    defender_position: FloatArray
    odom_from_world: FloatArray
    present: NDArray[np.bool_]
    events: dict[str, float | None]
    outcome: str | None
    clock_offset: int  # ns: the bag's receive clock minus the stamps' (median over the truth grid)


def _xyz(columns: Columns, prefix: str) -> FloatArray:
    return np.stack([columns[f"{prefix}.{axis}"] for axis in "xyz"], axis=-1).astype(float)


def _yaw(columns: Columns, prefix: str) -> FloatArray:
    return yaw_from_quaternion(*(columns[f"{prefix}.{axis}"] for axis in "xyzw"))


def _rotations(columns: Columns, prefix: str) -> FloatArray:
    return rotation_from_quaternion(*(columns[f"{prefix}.{axis}"] for axis in "xyzw"))


def _events(bag: _Bag) -> tuple[list[dict[str, Any]], str | None]:
    documents = []
    outcome = None
    for message in bag.objects(tp.TRUTH_EVENTS):
        try:
            document = json.loads(message.data)
            float(document["t"])
            str(document["event"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise BagError(f"{bag.path}: malformed /truth/events message {message.data!r}") from None
        if document["event"] == "outcome":
            outcome = str(document.get("outcome"))
        else:
            documents.append(document)
    return documents, outcome


def _truth(bag: _Bag, max_age_ns: int) -> _Truth:
    ground = bag.columns(tp.TRUTH_TARGET_GROUND)
    if ground is None:
        raise BagError(f"{bag.path}: no /truth/target_ground messages: the metrics need ground truth "
                       "(the emulator's, or a motion-capture bridge publishing our truth topics)")
    stamps, columns = ground
    order = np.argsort(stamps, kind="stable")
    grid = stamps[order]
    if np.any(np.diff(grid) == 0):
        raise BagError(f"{bag.path}: /truth/target_ground repeats a stamp")
    heading = _yaw(columns, "pose.pose.orientation")[order]
    K, n = len(grid), len(bag.defenders)
    intruder_position = np.full((K, 3), np.nan)
    intruder_velocity = np.full((K, 3), np.nan)
    intruder = bag.columns(tp.TRUTH_INTRUDER)
    if intruder is not None:
        s, c = intruder
        try:
            rotations = _rotations(c, "pose.pose.orientation")
        except ValueError as error:
            raise BagError(f"{bag.path}: {tp.TRUTH_INTRUDER.name}: {error}") from None
        velocity = np.einsum("kij,kj->ki", rotations, _xyz(c, "twist.twist.linear"))
        intruder_position = _aligned(grid, s, _xyz(c, "pose.pose.position"), max_age_ns, np.nan)
        intruder_velocity = _aligned(grid, s, velocity, max_age_ns, np.nan)
    positions = np.full((K, n, 3), np.nan)
    transforms = np.full((K, n, 4), np.nan)
    for i, ns in enumerate(bag.defenders):
        pose = bag.columns(tp.TRUTH_POSE, ns)
        if pose is not None:
            positions[:, i] = _aligned(grid, pose[0], _xyz(pose[1], "pose.position"), max_age_ns, np.nan)
        frame = bag.columns(tp.TRUTH_ODOM_FROM_WORLD, ns)
        if frame is not None:
            s, c = frame
            rows = np.column_stack((_xyz(c, "transform.translation"), _yaw(c, "transform.rotation")))
            transforms[:, i] = _aligned(grid, s, rows, max_age_ns, np.nan)
    documents, outcome = _events(bag)
    events: dict[str, float | None] = dict.fromkeys(EVENT_NAMES)
    for document in documents:
        if events.get(document["event"]) is None:
            events[document["event"]] = float(document["t"])
    for i, ns in enumerate(bag.defenders):
        removed = events.get(f"removed:{ns}")
        if removed is not None:
            positions[grid >= to_nanoseconds(removed), i] = np.nan
    present = np.isfinite(positions).all(axis=2)
    received = bag.stream(tp.TRUTH_TARGET_GROUND)
    assert received is not None
    offset = int(np.median(np.asarray(received.received, dtype=np.int64) - stamps))
    return _Truth(grid, _xyz(columns, "pose.pose.position")[order], heading,
                  columns["twist.twist.linear.x"][order].astype(float),
                  columns["twist.twist.angular.z"][order].astype(float), intruder_position, intruder_velocity,
                  positions, transforms, present, events, outcome, offset)


def _new_log(bag: _Bag, truth: _Truth) -> RunLog:
    custom = bag.custom
    scenario = custom.get(_CUSTOM + "scenario") or bag.path.name
    try:
        seed = int(custom.get(_CUSTOM + "seed", "-1"))
    except ValueError:
        raise BagError(f"{bag.path}: custom_data seed is not an integer") from None
    log = allocate(scenario, seed, bag.defenders, len(truth.grid), 0.01)
    log.t = truth.grid / 1e9
    log.ground_position = truth.ground_position
    log.ground_heading = truth.ground_heading
    log.ground_speed = truth.ground_speed
    log.ground_yaw_rate = truth.ground_yaw_rate
    log.intruder_position = truth.intruder_position
    log.intruder_velocity = truth.intruder_velocity
    log.defender_position = truth.defender_position
    log.odom_from_world = truth.odom_from_world
    log.events = truth.events
    log.outcome = truth.outcome
    # The PCRB's schedule: a sensing message is a scan that delivered that target's point, at its capture stamp,
    # when it was received (on the stamps' clock; the first of repeats).
    sensing = ((tp.SENSING_TARGET_GROUND, log.ground_fix_stamps, log.ground_fix_delivered),
               (tp.SENSING_INTRUDER, log.intruder_fix_stamps, log.intruder_fix_delivered))
    for topic, stamps, delivered in sensing:
        for i, ns in enumerate(bag.defenders):
            found, stream = bag.columns(topic, ns), bag.stream(topic, ns)
            if found is not None and stream is not None:
                unique, first = np.unique(found[0], return_index=True)
                stamps[i] = unique / 1e9
                delivered[i] = (np.asarray(stream.received, dtype=np.int64)[first] - truth.clock_offset) / 1e9
    return log


def _estimate_rows(columns: Columns) -> FloatArray:
    """RunLog estimate columns (x, y, z, heading, yaw rate, speed) of estimate messages."""
    return np.column_stack((_xyz(columns, "pose.pose.position"), _yaw(columns, "pose.pose.orientation"),
                            columns["twist.twist.angular.z"], columns["twist.twist.linear.x"]))


def _phases(bag: _Bag, ns: str, grid: IntArray, clock_offset: int,
            transitions: list[dict[str, Any]]) -> NDArray[np.int8]:
    """A Defender's phase code at each grid time. std_msgs/String has no stamp: its first phase holds from
    the time it was received, taken to the stamps' clock by ``clock_offset`` (receive − stamp, ns); every
    change after it from the exact time its ``mission/transition`` carries (its receive time, which lags by
    the recorder's delay, if the bag has no transitions of this Defender)."""
    messages = bag.objects(tp.MISSION_PHASE, ns)
    stream = bag.stream(tp.MISSION_PHASE, ns)
    if not messages or stream is None:
        return np.full(len(grid), ABSENT, dtype=np.int8)
    try:
        codes = [PHASE_CODE[to_phase(m)] for m in messages]
    except ValueError as error:
        raise BagError(f"{bag.path}: {tp.topic_name(tp.MISSION_PHASE, ns)}: {error}") from None
    times = [int(received) - clock_offset for received in stream.received]
    own = [row for row in transitions if row["defender"] == ns]
    if own:
        times = times[:1] + [to_nanoseconds(row["t"]) for row in own]
        codes = codes[:1] + [PHASE_CODE[Phase(row["to"])] for row in own]
    return _aligned(grid, np.asarray(times, dtype=np.int64), np.asarray(codes, dtype=np.int8), None, ABSENT)


def _transitions(bag: _Bag) -> list[dict[str, Any]]:
    rows = []
    for ns in bag.defenders:
        for message in bag.objects(tp.MISSION_TRANSITION, ns):
            try:
                rows.append({**to_transition(message).as_dict(), "defender": ns})
            except ValueError as error:
                raise BagError(f"{bag.path}: {tp.topic_name(tp.MISSION_TRANSITION, ns)}: {error}") from None
    return rows


_READ_LOG_TOPICS = {tp.ESTIMATE_TARGET_GROUND, tp.ESTIMATE_INTRUDER, tp.ESTIMATE_PHASE_GAPS, tp.MISSION_PHASE,
                    tp.MISSION_TRANSITION, tp.SENSING_TARGET_GROUND, tp.SENSING_INTRUDER}


def read_log(path: str | Path, *, max_age_s: float = 0.1) -> RunLog:
    """The :class:`RunLog` of a bag with our topics, on the grid of ``/truth/target_ground`` stamps.

    Estimates and gaps are the Defenders' own messages (latest at or before each sample, at most
    ``max_age_s`` old); phases the first ``mission/phase`` received (the receive clock is mapped to
    the stamps' by the median receive − stamp offset of the truth, 0 for our bags; a ``ros2 bag
    record`` without sim time receives on the wall clock), then each change at its transition's time
    (:func:`_phases`); transitions, events and the outcome from
    their topics; the fix stamps from the sensing topics' header stamps. Not in a bag, so left empty:
    the commanded radius (NaN), filter consistency (NIS needs the filter's innovation), rejected-input
    counters, wall time.
    """
    bag = _open_bag(path, lambda topic: topic.direction is tp.Direction.TRUTH or topic in _READ_LOG_TOPICS)
    max_age_ns = to_nanoseconds(max_age_s)
    truth = _truth(bag, max_age_ns)
    log = _new_log(bag, truth)
    grid = truth.grid
    log.transitions = _transitions(bag)  # first: the phases change at their times
    for i, ns in enumerate(bag.defenders):
        for topic, target in ((tp.ESTIMATE_TARGET_GROUND, log.est_ground), (tp.ESTIMATE_INTRUDER, log.est_intruder)):
            found = bag.columns(topic, ns)
            if found is not None:
                target[:, i] = _aligned(grid, found[0], _estimate_rows(found[1]), max_age_ns, np.nan)
        gaps = bag.columns(tp.ESTIMATE_PHASE_GAPS, ns)
        if gaps is not None:
            stamps, c = gaps
            log.gaps[:, i] = _aligned(grid, stamps, np.column_stack((c["vector.x"], c["vector.y"])), max_age_ns, np.nan)
        phases = _phases(bag, ns, grid, truth.clock_offset, log.transitions)
        log.phase[:, i] = np.where(truth.present[:, i], phases, ABSENT)
    return log


# ---------------------------------------------------------------------------------------------- inputs, replay

_INPUT_TOPICS = {tp.ODOM, tp.SENSING_TARGET_GROUND, tp.SENSING_INTRUDER, tp.SENSING_FRIENDLIES}


def _points(bag: _Bag, topic: tp.Topic, ns: str) -> dict[int, tuple[int, int, FloatArray]]:
    """Per header stamp (ns): (received ns, order, point) of a PointStamped topic."""
    found = bag.columns(topic, ns)
    stream = bag.stream(topic, ns)
    if found is None or stream is None:
        return {}
    stamps, columns = found
    points = _xyz(columns, "point")
    points.flags.writeable = False
    return {int(s): (r, o, points[k]) for k, (s, r, o) in enumerate(zip(stamps.tolist(), stream.received,
                                                                         stream.order, strict=True))}


def _inputs(bag: _Bag, ns: str) -> list[tuple[int, int, int, Odometry | SensorScan]]:
    """(received ns, kind 0 = odometry / 1 = scan, order, item) of one Defender, sorted."""
    items: list[tuple[int, int, int, Odometry | SensorScan]] = []
    odom = bag.columns(tp.ODOM, ns)
    stream = bag.stream(tp.ODOM, ns)
    if odom is not None and stream is not None:
        stamps, c = odom
        position = _xyz(c, "pose.pose.position")
        try:
            rotation = _rotations(c, "pose.pose.orientation")
        except ValueError as error:
            raise BagError(f"{bag.path}: {tp.topic_name(tp.ODOM, ns)}: {error}") from None
        velocity = np.einsum("kij,kj->ki", rotation, _xyz(c, "twist.twist.linear"))
        for array in (position, rotation, velocity):
            array.flags.writeable = False
        for k, (s, r, o) in enumerate(zip(stamps.tolist(), stream.received, stream.order, strict=True)):
            items.append((r, 0, o, Odometry(from_nanoseconds(s), position[k], rotation[k], velocity[k])))
    ground = _points(bag, tp.SENSING_TARGET_GROUND, ns)
    intruder = _points(bag, tp.SENSING_INTRUDER, ns)
    friendlies: dict[int, tuple[int, int, FloatArray]] = {}
    friend_stream = bag.stream(tp.SENSING_FRIENDLIES, ns)
    if friend_stream is not None:
        for message, r, o in zip(bag.objects(tp.SENSING_FRIENDLIES, ns), friend_stream.received,
                                 friend_stream.order, strict=True):
            stamp = int(message.header.stamp.sec) * NS_PER_S + int(message.header.stamp.nanosec)
            poses = message.poses
            points = NO_FRIENDLIES
            if poses:
                points = np.array([(p.position.x, p.position.y, p.position.z) for p in poses], dtype=float)
                points.flags.writeable = False
            friendlies[stamp] = (r, o, points)
    for stamp in sorted(ground.keys() | intruder.keys() | friendlies.keys()):
        parts = [part for part in (ground.get(stamp), intruder.get(stamp), friendlies.get(stamp)) if part is not None]
        scan = SensorScan(
            stamp=from_nanoseconds(stamp),
            target_ground=ground[stamp][2] if stamp in ground else None,
            intruder=intruder[stamp][2] if stamp in intruder else None,
            friendlies=friendlies[stamp][2] if stamp in friendlies else NO_FRIENDLIES,
        )
        # A scan is delivered when its last part has been received.
        items.append((max(p[0] for p in parts), 1, min(p[1] for p in parts), scan))
    items.sort(key=lambda item: item[:3])
    return items


def read_inputs(path: str | Path) -> dict[str, list[Odometry | SensorScan]]:
    """Each Defender's inputs in delivery order: odometry (100 Hz) and scans (the three sensing topics
    of one stamp merged; a missing intruder is None, no friendlies (0, 3)). Never its estimates."""
    bag = _open_bag(path, lambda topic: topic in _INPUT_TOPICS)
    return {ns: [item[3] for item in _inputs(bag, ns)] for ns in bag.defenders}


def _bag_params(bag: _Bag) -> DefenderParams:
    text = bag.custom.get(_CUSTOM + "defender_params")
    if text is None:
        return DefenderParams()
    try:
        return from_mapping(DefenderParams, json.loads(text))
    except (json.JSONDecodeError, ParameterError) as error:
        raise BagError(f"{bag.path}: recorded defender_params are invalid: {error}") from None


def replay_offline(path: str | Path, params: DefenderParams | None = None, *, max_age_s: float = 0.1) -> RunLog:
    """Replay a bag's inputs into fresh brains and log their estimates against the bag's truth.

    ``params``: the Defenders' parameters (default: those recorded in the bag, else the defaults).
    Each brain gets odometry, then the scans received with it, then ``step`` at the odometry stamp
    (the runner's order); its telemetry is logged like the runner does, aligned to the truth grid.
    """
    started = time.perf_counter()
    bag = _open_bag(path, lambda topic: topic.direction is tp.Direction.TRUTH or topic in _INPUT_TOPICS)
    params = _bag_params(bag) if params is None else params
    max_age_ns = to_nanoseconds(max_age_s)
    truth = _truth(bag, max_age_ns)
    log = _new_log(bag, truth)
    grid = truth.grid
    position = {int(s): k for k, s in enumerate(grid.tolist())}
    consistency: list[tuple[float, int, float, float]] = []
    log.counters = {}
    for i, ns in enumerate(bag.defenders):
        replay = _Replay(DefenderBrain(params), i, log, position)
        for _, _, _, item in _inputs(bag, ns):
            replay.feed(item)
        replay.close()
        replay.store(grid, truth.present[:, i], max_age_ns)
        consistency += replay.consistency
        log.transitions += [{**tr.as_dict(), "defender": ns} for tr in replay.brain.mission.transitions]
        log.counters[ns] = replay.brain.rejections()
    consistency.sort(key=lambda row: (row[0], row[1]))
    log.consistency = np.array(consistency, dtype=float).reshape(-1, 4)
    log.wall_time_s = time.perf_counter() - started
    return log


_Row = tuple[int, float, float, float, float, float, float]


class _Replay:
    """One Defender's brain fed from a bag, and what it reported at each step (as the runner logs it)."""

    def __init__(self, brain: DefenderBrain, index: int, log: RunLog, grid_index: dict[int, int]) -> None:
        self.brain = brain
        self.index = index
        self.log = log
        self.grid_index = grid_index  # truth sample of each grid stamp (ns)
        self.tick: float | None = None  # the open tick: its odometry is in, its step is due
        self.updated = False  # an accepted Target 1 update in the open tick
        self.steps: list[int] = []
        self.phases: list[int] = []
        self.ground: list[_Row] = []
        self.intruder: list[_Row] = []
        self.gaps: list[tuple[int, float, float]] = []
        self.radius: list[float] = []
        self.consistency: list[tuple[float, int, float, float]] = []

    def feed(self, item: Odometry | SensorScan) -> None:
        if isinstance(item, Odometry):
            self.close()
            self.brain.on_odometry(item)
            self.tick, self.updated = item.stamp, False
        else:
            self.brain.on_scan(item)
            update = self.brain.last_ground_update
            self.updated |= update is not None and update.accepted

    def close(self) -> None:
        """Step the brain at the open tick and log its telemetry."""
        t = self.tick
        if t is None:
            return
        self.tick = None
        brain = self.brain
        brain.step(t)
        phase, ground, intruder, gaps, radius = sample_defender(brain)
        row = len(self.steps)
        self.steps.append(to_nanoseconds(t))
        self.phases.append(phase)
        for estimate, rows in ((ground, self.ground), (intruder, self.intruder)):
            if estimate is not None:
                rows.append((row, *estimate))
        if gaps is not None:
            self.gaps.append((row, *gaps))
        self.radius.append(radius)
        k = self.grid_index.get(self.steps[-1])
        if self.updated and brain.phase is Phase.PHASE1 and k is not None:
            log = self.log
            self.consistency.append(consistency_sample(
                t, self.index, brain, log.odom_from_world[k, self.index], log.ground_position[k],
                float(log.ground_heading[k]), float(log.ground_yaw_rate[k]), float(log.ground_speed[k])))

    def store(self, grid: IntArray, present: NDArray[np.bool_], max_age_ns: int) -> None:
        """Put the per-step telemetry on the truth grid (latest step at or before each sample)."""
        log, i = self.log, self.index
        steps = np.asarray(self.steps, dtype=np.int64)
        idx = _latest(grid, steps, max_age_ns)
        valid = (idx >= 0) & present
        at = np.maximum(idx, 0)
        log.phase[:, i] = np.where(valid, np.asarray([*self.phases, ABSENT], dtype=np.int8)[at], ABSENT)
        log.radius[:, i] = np.where(valid, np.asarray([*self.radius, math.nan])[at], np.nan)
        for rows, target, width in ((self.ground, log.est_ground, 6), (self.intruder, log.est_intruder, 6),
                                    (self.gaps, log.gaps, 2)):
            per_step = np.full((len(steps) + 1, width), np.nan)
            if rows:
                table = np.array(rows, dtype=float)
                per_step[table[:, 0].astype(np.intp)] = table[:, 1:]
            target[:, i] = np.where(valid[:, None], per_step[at], np.nan)
