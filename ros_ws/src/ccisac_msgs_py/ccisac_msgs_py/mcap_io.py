"""Write and read rosbag2-compatible MCAP files for the CC-ISAC topics.

Writer (what ``ros2 bag record -s mcap`` produces): profile ``ros2``; one schema per
message type, named ``pkg/msg/Type``, encoding ``ros2msg``, data from
:func:`ccisac_msgs_py.schemas.schema_text`; one channel per topic, message encoding
``cdr``, metadata ``offered_qos_profiles`` (rosbag2 Jazzy YAML) and
``topic_type_hash``. Chunked and zstd-compressed: a writer that dies mid-run leaves a
file that readers can recover up to its last complete chunk, so keep chunks small
(``DEFAULT_CHUNK_BYTES``).

The low-level ``mcap.writer.Writer`` is used because ``mcap_ros2.writer.Writer`` does
not write ``offered_qos_profiles`` (docs/reference.md section 6).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from . import schemas
from .topics import Durability, QosSpec, Reliability, Topic, by_name

#: Chunk size [bytes]: ~0.5 s of the graph's state topics at 30 fps without full frames,
#: so a killed recorder loses at most about that much.
DEFAULT_CHUNK_BYTES = 256 * 1024

# rmw's infinite duration (INT64_MAX ns) as rosbag2 writes it.
_INFINITE = {"sec": 9223372036, "nsec": 854775807}


def offered_qos_yaml(qos: QosSpec) -> str:
    """The ``offered_qos_profiles`` channel metadata for one publisher, rosbag2 Jazzy format."""
    rel = "reliable" if qos.reliability is Reliability.RELIABLE else "best_effort"
    dur = "volatile" if qos.durability is Durability.VOLATILE else "transient_local"
    inf = f"\n    sec: {_INFINITE['sec']}\n    nsec: {_INFINITE['nsec']}"
    return (
        f"- history: keep_last\n  depth: {qos.depth}\n  reliability: {rel}\n  durability: {dur}\n"
        f"  deadline:{inf}\n  lifespan:{inf}\n  liveliness: automatic\n  liveliness_lease_duration:{inf}\n"
        "  avoid_ros_namespace_conventions: false\n"
    )


class McapWriter:
    """rosbag2-compatible MCAP writer. Use as a context manager.

    ``write(topic, msg, log_time_ns)`` serialises a ROS message to CDR;
    ``write_cdr(topic, data, log_time_ns)`` takes bytes already serialised (the raw
    recorder). Channels and schemas are registered on first use of a topic.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = DEFAULT_CHUNK_BYTES, compression: str = "zstd"):
        self.path = Path(path)
        self._fh = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile="ros2", library="ccisac")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._closed = False

    def _channel(self, topic: Topic) -> int:
        cid = self._channels.get(topic.name)
        if cid is not None:
            return cid
        type_name = schemas.ros_type_name(topic.msg_type)
        sid = self._schemas.get(type_name)
        if sid is None:
            sid = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=schemas.schema_text(type_name).encode()
            )
            self._schemas[type_name] = sid
        cid = self._writer.register_channel(
            topic=topic.name,
            message_encoding="cdr",
            schema_id=sid,
            metadata=self._metadata(topic, type_name),
        )
        self._channels[topic.name] = cid
        self._seq[topic.name] = 0
        self.counts[topic.name] = 0
        return cid

    @staticmethod
    def _metadata(topic: Topic, type_name: str) -> dict[str, str]:
        """rosbag2's channel metadata; ``topic_type_hash`` only where the type's description is installed
        (rosbag2 reads channels without it, as in bags before Jazzy; ``schemas.FALLBACK_MSG_TEXT``)."""
        meta = {"offered_qos_profiles": offered_qos_yaml(topic.qos)}
        try:
            meta["topic_type_hash"] = schemas.type_hash(type_name)
        except FileNotFoundError:
            pass
        return meta

    def write_cdr(self, topic: Topic, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        cid = self._channel(topic)
        seq = self._seq[topic.name]
        self._writer.add_message(
            channel_id=cid,
            log_time=int(log_time_ns),
            data=bytes(data),
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
            sequence=seq,
        )
        self._seq[topic.name] = seq + 1
        self.counts[topic.name] += 1

    def write(self, topic: Topic, msg, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        from rclpy.serialization import serialize_message

        if not isinstance(msg, topic.msg_class):
            raise TypeError(f"{topic.name}: expected {topic.msg_type}, got {type(msg).__name__}")
        self.write_cdr(topic, serialize_message(msg), log_time_ns, publish_time_ns)

    def flush(self, fsync: bool = False) -> None:
        """Close the open chunk and push it to the file (bounds what a killed writer loses)."""
        self._writer.flush()
        self._fh.flush()
        if fsync:
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._fh.close()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class RecordedMessage:
    """One message read back: topic, type, CDR bytes and times [ns]."""

    topic: str
    msg_type: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int

    def deserialize(self):
        """The ROS message (via rclpy's CDR deserialiser and the contract's type for this topic)."""
        from rclpy.serialization import deserialize_message

        return deserialize_message(self.data, by_name(self.topic).msg_class)


class McapReadError(ValueError):
    """A truncated, corrupt or foreign MCAP file; the message names the file and the byte offset."""

    def __init__(self, path, offset: int, reason: str):
        super().__init__(f"{path}: {reason} (at byte offset {offset})")
        self.path = Path(path)
        self.offset = offset
        self.reason = reason


@dataclass
class ReadReport:
    """What :func:`read_messages` met: messages read, and where a damaged file stopped."""

    messages: int = 0
    partial: bool = False
    error: str = ""


def read_messages(
    path: str | Path, topics: list[str] | None = None, *, allow_partial: bool = False, report: ReadReport | None = None
) -> Iterator[RecordedMessage]:
    """Iterate the messages of a ros2 MCAP file in file order (the recorder writes in receive order).

    Reads the file as a record stream, so a file whose writer was killed (no summary,
    a cut last chunk) is read up to its last complete chunk. A damaged or foreign file
    raises :class:`McapReadError` naming the file and offset, unless ``allow_partial``:
    then iteration stops there and ``report.partial``/``report.error`` say so.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    report = report if report is not None else ReadReport()
    wanted = set(topics) if topics else None
    schemas_by_id: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as fh:
        try:
            for record in StreamReader(fh, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas_by_id[record.id] = record
                elif isinstance(record, Channel):
                    if record.message_encoding != "cdr":
                        raise McapReadError(path, fh.tell(), f"channel {record.topic!r} is not cdr-encoded")
                    channels[record.id] = record
                elif isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        raise McapReadError(path, fh.tell(), f"message on unknown channel {record.channel_id}")
                    if wanted is not None and ch.topic not in wanted:
                        continue
                    schema = schemas_by_id.get(ch.schema_id)
                    report.messages += 1
                    yield RecordedMessage(
                        topic=ch.topic,
                        msg_type=schema.name if schema else "",
                        data=record.data,
                        log_time_ns=record.log_time,
                        publish_time_ns=record.publish_time,
                    )
        except (McapError, EOFError, ValueError, OSError, struct.error) as exc:  # struct: a record cut short
            if isinstance(exc, McapReadError):
                err = exc
            else:
                kind = "not an MCAP file" if "magic" in type(exc).__name__.lower() else "truncated or corrupt MCAP"
                err = McapReadError(path, fh.tell(), f"{kind}: {type(exc).__name__}: {exc}")
            if not allow_partial:
                raise err from None
            report.partial = True
            report.error = str(err)
