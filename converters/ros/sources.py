"""Reading recordings: MCAP files (any schema encoding), ROS 1 ``.bag`` files, ROS 2 bag directories.

Every format is read by its own library and presented the same way: a list of topics and a stream
of ``(topic, msgtype, log_time, decoded message)``. Library errors (truncated chunks, bad magic,
unknown schemas) become one :class:`ConversionError` naming the file and, where known, the topic.
"""

from __future__ import annotations

import json
import stat
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import IO, Any, NamedTuple, Protocol

from converters.ros.chunks import bound_ros1_chunks, check_mcap_chunks, check_rosbag2_mcap_chunks
from raydata.errors import ConversionError, one_line
from raydata.inputs import check_input

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_MAGIC = b"#ROSBAG V2.0\n"


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int
    encoding: str  # "ros2msg/cdr", "ros1msg/ros1", "protobuf", "jsonschema/json", ...


class Message(NamedTuple):
    topic: str
    msgtype: str
    log_time: int  # ns
    msg: Any


def is_recording(path: Path) -> bool:
    """A ``.mcap`` / ``.bag`` file or a ROS 2 bag directory (``metadata.yaml`` inside): by name only,
    so claiming a path never opens it (a FIFO named ``x.mcap`` is refused by ``open_recording``)."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in (".mcap", ".bag")


def open_recording(path: Path) -> Recording:
    """Open ``path`` with the library for its format. Raises ``ConversionError`` when unreadable."""
    path = Path(path)
    if stat.S_ISDIR(check_input(path).st_mode):
        if not (path / "metadata.yaml").is_file():
            raise ConversionError(f"{path}: a directory without metadata.yaml is not a ROS 2 bag")
        check_input(path / "metadata.yaml", directory_ok=False)
        return Rosbag2Recording(path)
    with open(path, "rb") as f:
        head = f.read(32)  # long enough for the Git LFS pointer's first line
    if head.startswith(MCAP_MAGIC):
        return McapRecording(path)
    if head.startswith(BAG_MAGIC):
        return Rosbag1Recording(path)
    if head.startswith(b"version https://git-lfs"):
        raise ConversionError(f"{path}: this is a Git LFS pointer, not the recording (run `git lfs pull`)")
    raise ConversionError(f"{path}: not an MCAP file or ROS 1 bag (file starts with {head[:8]!r})")


class Recording:
    """A recording opened for reading; use as a context manager."""

    path: Path
    topics: list[TopicInfo]
    start_ns: int
    end_ns: int

    def messages(self, topics: Iterable[str]) -> Iterator[Message]:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def topic(self, name: str) -> TopicInfo | None:
        return next((t for t in self.topics if t.topic == name), None)


# -- MCAP ------------------------------------------------------------------------------------------


class McapDecoderFactory(Protocol):
    """What the mcap reader calls a decoder factory (:class:`mcap.decoder.DecoderFactory`, e.g.
    ``mcap_ros2.decoder.DecoderFactory``): the decode function for a channel's message encoding and
    schema, or ``None`` when it does not handle them."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None: ...


#: MCAP message encoding -> a zero-argument callable making its decoder factory. Each recording makes
#: its own factories (they cache decoders by schema id, which only means something within one file).
MCAP_DECODER_FACTORIES: dict[str, Callable[[], McapDecoderFactory]] = {}


def register_mcap_decoder(encoding: str, make_factory: Callable[[], McapDecoderFactory]) -> None:
    """Decode MCAP channels whose message encoding is ``encoding`` with factories ``make_factory()``
    builds (replacing any registered before), such as an ``mcap.decoder.DecoderFactory`` subclass.

    Decoded messages must carry the fields raydata reads under their ROS names (``header.stamp``,
    ``data``, ``format``...; see docs/convert.md).
    """
    MCAP_DECODER_FACTORIES[encoding] = make_factory


def _json_decoder(data: bytes) -> Any:
    return json.loads(data, object_hook=lambda d: SimpleNamespace(**d))


class _JsonDecoders:
    """``json`` channels (Foxglove's JSON encoding): decoded without a schema, objects as attributes."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        return _json_decoder


class _Ros1Decoders:
    """``ros1msg`` schemas (MCAP written by ROS 1 tools) through rosbags' type system."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.typestore = get_typestore(Stores.EMPTY)

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        from rosbags.typesys import get_types_from_msg

        if schema is None:
            return None
        name = schema.name if "/msg/" in schema.name else schema.name.replace("/", "/msg/", 1)
        if name not in self.typestore.fielddefs:
            self.typestore.register(get_types_from_msg(schema.data.decode(), name))
        return lambda data: self.typestore.deserialize_ros1(data, name)


def _ros2_decoders() -> McapDecoderFactory:
    from mcap_ros2.decoder import DecoderFactory

    factory: McapDecoderFactory = DecoderFactory()
    return factory


def _protobuf_decoders() -> McapDecoderFactory:
    from mcap_protobuf.decoder import DecoderFactory

    factory: McapDecoderFactory = DecoderFactory()
    return factory


register_mcap_decoder("json", _JsonDecoders)
register_mcap_decoder("ros1", _Ros1Decoders)
register_mcap_decoder("cdr", _ros2_decoders)
register_mcap_decoder("protobuf", _protobuf_decoders)


class McapRecording(Recording):
    def __init__(self, path: Path) -> None:
        from mcap.reader import make_reader

        self.path = path
        self._file: IO[bytes] = open(path, "rb")  # noqa: SIM115  (the reader streams from it until close())
        self._factories: dict[str, McapDecoderFactory] = {}
        try:
            self._reader = make_reader(self._file)
            summary = self._reader.get_summary()
            # Before anything inflates a chunk: mcap reads through the chunk indexes when there are
            # any, else linearly through every record.
            check_mcap_chunks(self._file, path, [c.chunk_start_offset for c in summary.chunk_indexes]
                              if summary is not None and summary.chunk_indexes else None)
            if summary is not None and summary.channels:
                counts = summary.statistics.channel_message_counts if summary.statistics else {}
                channels = [(c, summary.schemas.get(c.schema_id),
                             counts.get(cid, 0)) for cid, c in summary.channels.items()]
                stats = summary.statistics
                self.start_ns = stats.message_start_time if stats else 0
                self.end_ns = stats.message_end_time if stats else 0
            else:
                channels = self._scan_channels()
        except ConversionError:
            self._file.close()
            raise
        except Exception as exc:  # mcap raises many types for damaged files
            error = self._damaged(exc)
            self._file.close()
            raise error from None
        self.topics = sorted(
            (TopicInfo(c.topic, schema.name if schema else "", n,
                       f"{schema.encoding if schema else 'none'}/{c.message_encoding}") for c, schema, n in channels),
            key=lambda t: t.topic)
        self._channel_type = {c.topic: (schema.name if schema else "") for c, schema, _ in channels}

    def _scan_channels(self) -> list[tuple[Any, Any, int]]:
        """No usable summary (unfinished or truncated file): count messages by reading them all."""
        seen: dict[int, list[Any]] = {}
        first = last = None
        for schema, channel, message in self._reader.iter_messages(log_time_order=False):
            entry = seen.setdefault(channel.id, [channel, schema, 0])
            entry[2] += 1
            first = message.log_time if first is None else min(first, message.log_time)
            last = message.log_time if last is None else max(last, message.log_time)
        self.start_ns, self.end_ns = first or 0, last or 0
        return [(channel, schema, count) for channel, schema, count in seen.values()]

    def _decoder(self, schema: Any, channel: Any) -> Callable[[bytes], Any]:
        """The decode function of ``channel``, from the factory registered for its message encoding."""
        encoding = channel.message_encoding
        factory = self._factories.get(encoding)
        if factory is None and encoding in MCAP_DECODER_FACTORIES:
            factory = self._factories[encoding] = MCAP_DECODER_FACTORIES[encoding]()
        decoder = factory.decoder_for(encoding, schema) if factory is not None else None
        if decoder is not None:
            return decoder
        if schema is None and factory is not None:
            raise ConversionError(f"{self.path}: topic {channel.topic} has no schema; cannot decode {encoding}")
        raise ConversionError(f"{self.path}: topic {channel.topic}: no decoder for "
                              f"{schema.encoding if schema is not None else 'none'}/{encoding} (raydata decodes "
                              f"{', '.join(sorted(MCAP_DECODER_FACTORIES))} messages)")

    def messages(self, topics: Iterable[str]) -> Iterator[Message]:
        wanted = list(topics)
        decoders: dict[int, Callable[[bytes], Any]] = {}
        topic = "?"
        try:
            for schema, channel, message in self._reader.iter_messages(topics=wanted):
                topic = channel.topic
                decode = decoders.get(channel.id)
                if decode is None:
                    decode = decoders[channel.id] = self._decoder(schema, channel)
                yield Message(topic, self._channel_type[topic], message.log_time, decode(message.data))
        except ConversionError:
            raise
        except Exception as exc:
            raise self._damaged(exc, topic) from None

    def _damaged(self, exc: Exception, topic: str | None = None) -> ConversionError:
        """The mcap library's error as one line: where in the file reading stopped. Its own text
        (record lengths of 19 digits, opcodes) tells a user nothing they can act on, so only the
        error's class name is kept."""
        try:
            where = f"near byte {self._file.tell():,} of {self.path.stat().st_size:,}"
        except (OSError, ValueError):
            where = "at an unknown position"
        at = f" while reading topic {topic}" if topic else ""
        return ConversionError(f"{self.path}: the MCAP file is truncated or corrupt {where}{at} "
                               f"({type(exc).__name__})")

    def close(self) -> None:
        self._file.close()


# -- rosbags: ROS 1 bags, ROS 2 bag directories (sqlite3 or mcap storage) ----------------------------


def _bag_error(path: Path, exc: Exception, topic: str | None = None) -> ConversionError:
    """A rosbags error as one line: its words (they name what is damaged), not its class or tuple repr."""
    detail = " ".join(str(a) for a in (exc.args[0] if len(exc.args) == 1 and isinstance(exc.args[0], tuple)
                                        else exc.args)) or type(exc).__name__
    detail = one_line(detail.replace("('", "").replace("',)", ""))
    at = f" at topic {topic}" if topic else ""
    return ConversionError(f"{path}: cannot read the bag{at}; it is truncated or corrupt, or not a bag ({detail})")


class RosbagsRecording(Recording):
    """Shared by both rosbags readers: topics from connections, messages deserialised by a typestore."""

    _fmt: str
    _reader: Any

    def _topics(self) -> None:
        conns = self._reader.connections
        self.start_ns = self._reader.start_time if conns else 0
        self.end_ns = self._reader.end_time if conns else 0
        counts: dict[str, TopicInfo] = {}
        for c in conns:
            prev = counts.get(c.topic)
            counts[c.topic] = TopicInfo(c.topic, c.msgtype, c.msgcount + (prev.count if prev else 0), self._fmt)
        self.topics = sorted(counts.values(), key=lambda t: t.topic)

    def _deserialize(self, raw: bytes, msgtype: str) -> Any:
        raise NotImplementedError

    def messages(self, topics: Iterable[str]) -> Iterator[Message]:
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        topic = "?"
        try:
            for conn, t, raw in self._reader.messages(connections=conns):
                topic = conn.topic
                yield Message(topic, conn.msgtype, int(t), self._deserialize(raw, conn.msgtype))
        except ConversionError:
            raise
        except Exception as exc:
            raise _bag_error(self.path, exc, topic) from None


class Rosbag1Recording(RosbagsRecording):
    """A ROS 1 ``.bag`` through rosbags' ``AnyReader`` (message definitions are embedded)."""

    _fmt = "ros1msg/ros1"

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader

        self.path = path
        self._reader = AnyReader([path])
        try:
            self._reader.open()
        except Exception as exc:  # rosbags raises its own error types per backend
            raise _bag_error(path, exc) from None
        try:
            for reader in self._reader.readers:
                bound_ros1_chunks(reader, path)
        except ConversionError:
            self.close()
            raise
        self._topics()

    def _deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._reader.deserialize(raw, msgtype)

    def close(self) -> None:
        if self._reader.stack:
            self._reader.close()


def _ros2_typestore(connections: list[Any]) -> Any:
    """A typestore of the bag's own message definitions (mcap storage, or metadata.yaml's type
    descriptions), else of ROS 2 Humble's standard types (sqlite3 bags carry none)."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    types: dict[str, Any] = {}
    for c in connections:
        if c.msgdef.format == MessageDefinitionFormat.MSG and c.msgdef.data:
            types.update(get_types_from_msg(c.msgdef.data, c.msgtype))
        elif c.msgdef.format == MessageDefinitionFormat.IDL and c.msgdef.data:
            sep = "=" * 80 + "\n"
            parts = c.msgdef.data.split(sep)[1:] if c.msgdef.data.startswith(f"{sep}IDL: ") else [c.msgdef.data]
            for part in parts:
                types.update(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
    if not types:
        return get_typestore(Stores.ROS2_HUMBLE)
    # The bag's own definitions only, as recorded (a type Humble spells differently must not win).
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


class Rosbag2Recording(RosbagsRecording):
    """A ROS 2 bag directory through rosbags' ``rosbag2.Reader``, whatever the directory is called
    (``AnyReader`` picks ROS 1 for names ending in ``.bag``, which bag directories often have)."""

    _fmt = "ros2msg/cdr"

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2 import Reader
        from rosbags.rosbag2.storage_mcap import McapReader as McapStorage

        self.path = path
        self._open = False
        try:
            self._reader = Reader(path)
            self._reader.open()
            self._open = True
            for storage in self._reader.storage.storages:  # a DirectoryReader: path is a directory
                if isinstance(storage, McapStorage):
                    file = Path(str(storage.path))  # a temporary copy when the bag is compressed whole
                    check_rosbag2_mcap_chunks(storage, file if file.parent == path else path)
            self._typestore = _ros2_typestore(self._reader.connections)
        except ConversionError:
            self.close()
            raise
        except Exception as exc:  # rosbags raises its own error types per storage plugin
            self.close()
            raise _bag_error(path, exc) from None
        self._topics()

    def _deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        if self._open:
            self._open = False
            self._reader.close()
