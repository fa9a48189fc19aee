"""Reading recordings: MCAP files (any schema encoding), ROS 1 ``.bag`` files, ROS 2 bag directories.

Every format is read by its own library and presented the same way: a list of topics and a stream
of ``(topic, msgtype, log_time, decoded message)``. Library errors (truncated chunks, bad magic,
unknown schemas) become one :class:`ConversionError` naming the file and, where known, the topic.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import IO, Any, Callable, Iterable, Iterator, NamedTuple

from raydata.errors import ConversionError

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
    """A ``.mcap`` / ``.bag`` file or a ROS 2 bag directory (``metadata.yaml`` inside)."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in (".mcap", ".bag")


def open_recording(path: Path) -> Recording:
    """Open ``path`` with the library for its format. Raises ``ConversionError`` when unreadable."""
    path = Path(path)
    if not path.exists():
        raise ConversionError(f"{path}: no such file or directory")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise ConversionError(f"{path}: a directory without metadata.yaml is not a ROS 2 bag")
        return RosbagsRecording(path)
    with open(path, "rb") as f:
        head = f.read(32)  # long enough for the Git LFS pointer's first line
    if head.startswith(MCAP_MAGIC):
        return McapRecording(path)
    if head.startswith(BAG_MAGIC):
        return RosbagsRecording(path)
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


def _json_decoder(data: bytes) -> Any:
    return json.loads(data, object_hook=lambda d: SimpleNamespace(**d))


class _Ros1Decoders:
    """``ros1msg`` schemas (MCAP written by ROS 1 tools) through rosbags' type system."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.typestore = get_typestore(Stores.EMPTY)

    def decoder(self, schema: Any) -> Callable[[bytes], Any]:
        from rosbags.typesys import get_types_from_msg

        name = schema.name if "/msg/" in schema.name else schema.name.replace("/", "/msg/", 1)
        if name not in self.typestore.fielddefs:
            self.typestore.register(get_types_from_msg(schema.data.decode(), name))
        return lambda data: self.typestore.deserialize_ros1(data, name)


class McapRecording(Recording):
    def __init__(self, path: Path) -> None:
        from mcap.reader import make_reader

        self.path = path
        self._file: IO[bytes] = open(path, "rb")
        self._ros1 = _Ros1Decoders()
        try:
            self._reader = make_reader(self._file)
            summary = self._reader.get_summary()
            if summary is not None and summary.channels:
                counts = summary.statistics.channel_message_counts if summary.statistics else {}
                channels = [(c, summary.schemas.get(c.schema_id), counts.get(cid, 0)) for cid, c in summary.channels.items()]
                stats = summary.statistics
                self.start_ns = stats.message_start_time if stats else 0
                self.end_ns = stats.message_end_time if stats else 0
            else:
                channels = self._scan_channels()
        except ConversionError:
            self._file.close()
            raise
        except Exception as exc:  # mcap raises many types for damaged files
            self._file.close()
            raise ConversionError(f"{path}: cannot read MCAP ({type(exc).__name__}: {exc})") from None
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
        return [tuple(v) for v in seen.values()]  # type: ignore[misc]

    def _decoder(self, schema: Any, channel: Any) -> Callable[[bytes], Any]:
        encoding = channel.message_encoding
        if encoding == "json":
            return _json_decoder
        if schema is None:
            raise ConversionError(f"{self.path}: topic {channel.topic} has no schema; cannot decode {encoding}")
        if encoding == "ros1":
            return self._ros1.decoder(schema)
        if encoding == "cdr":
            from mcap_ros2.decoder import DecoderFactory as Ros2Factory

            decoder = Ros2Factory().decoder_for(encoding, schema)
        elif encoding == "protobuf":
            from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory

            decoder = ProtobufFactory().decoder_for(encoding, schema)
        else:
            decoder = None
        if decoder is None:
            raise ConversionError(f"{self.path}: topic {channel.topic}: no decoder for {schema.encoding}/{encoding}")
        return decoder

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
            raise ConversionError(f"{self.path}: cannot read MCAP at topic {topic} "
                                  f"({type(exc).__name__}: {exc}); the file may be truncated or corrupt") from None

    def close(self) -> None:
        self._file.close()


# -- rosbags: ROS 1 bags, ROS 2 bag directories (sqlite3 or mcap storage) ----------------------------


class RosbagsRecording(Recording):
    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.rosbag2 import Reader as Rosbag2Reader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self._reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        if path.is_dir():
            # AnyReader picks the format by suffix, and bag directories are often named "x.bag".
            self._reader.is2 = True
            self._reader.readers = [Rosbag2Reader(path)]
        try:
            self._reader.open()
        except Exception as exc:  # rosbags raises its own error types per backend
            raise ConversionError(f"{path}: cannot read bag ({type(exc).__name__}: {exc})") from None
        self.start_ns = self._reader.start_time if self._reader.connections else 0
        self.end_ns = self._reader.end_time if self._reader.connections else 0
        counts: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            prev = counts.get(c.topic)
            fmt = "ros2msg/cdr" if self._reader.is2 else "ros1msg/ros1"
            counts[c.topic] = TopicInfo(c.topic, c.msgtype, c.msgcount + (prev.count if prev else 0), fmt)
        self.topics = sorted(counts.values(), key=lambda t: t.topic)

    def messages(self, topics: Iterable[str]) -> Iterator[Message]:
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        topic = "?"
        try:
            for conn, t, raw in self._reader.messages(connections=conns):
                topic = conn.topic
                yield Message(topic, conn.msgtype, int(t), self._reader.deserialize(raw, conn.msgtype))
        except Exception as exc:
            raise ConversionError(f"{self.path}: cannot read bag at topic {topic} "
                                  f"({type(exc).__name__}: {exc}); the file may be truncated or corrupt") from None

    def close(self) -> None:
        if self._reader.stack:
            self._reader.close()
