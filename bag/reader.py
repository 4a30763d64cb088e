"""Reading bags: a bag directory (rosbag2 layout) or a single .mcap file, ours or another ROS 2 tool's.

Messages come back as the recorded CDR bytes with their topic, type and times. A file that lacks its summary
(a recorder killed with SIGKILL) is read record by record up to its last complete chunk.
"""
import logging
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import yaml
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from bag.writer import Topic

log = logging.getLogger(__name__)
# What the mcap library raises on a file cut short inside a record or a chunk.
TRUNCATION_ERRORS = (McapError, EOFError, ValueError, struct.error, zstandard.ZstdError)


@dataclass
class RecordedMessage:
    topic: str
    type: str
    data: bytes
    """The message's CDR bytes, exactly as published."""
    log_time: int
    """Receive time, ns since the epoch."""
    publish_time: int
    """Send time, ns since the epoch."""


def bag_files(path: str | Path) -> list[Path]:
    """The MCAP files of a bag: a .mcap path itself, or a directory's files: those metadata.yaml lists, in its
    order, then any others (a recorder killed after a split) by their _<index>."""
    path = Path(path)
    if path.is_file():
        return [path]
    listed = []
    meta = path / "metadata.yaml"
    if meta.is_file():
        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        listed = [path / p for p in info.get("relative_file_paths", []) if (path / p).is_file()]

    def index(p: Path):
        tail = p.stem.rsplit("_", 1)[-1]
        return (0, int(tail), p.name) if tail.isdigit() else (1, 0, p.name)
    files = listed + sorted((p for p in path.glob("*.mcap") if p not in listed), key=index)
    if not files:
        raise FileNotFoundError(f"no .mcap files in {path}")
    return files


def scan_records(path: Path) -> Iterator:
    """Every record of a file in file order (chunks opened), stopping quietly where the file was cut short."""
    with open(path, "rb") as f:
        records = StreamReader(f).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except TRUNCATION_ERRORS as e:
                log.warning("%s ends early (%s: %s); read up to the last complete chunk",
                            path, type(e).__name__, e)
                return
            yield record


class McapFileReader:
    """One MCAP file: its topics and messages, from the summary when present, else from a record scan."""

    def __init__(self, path: Path):
        self.path = Path(path)
        with open(self.path, "rb") as f:
            try:
                self.summary = make_reader(f).get_summary()
            except TRUNCATION_ERRORS:
                self.summary = None
        self.complete = self.summary is not None
        if self.complete:
            self.schemas = dict(self.summary.schemas)
            self.channels = dict(self.summary.channels)
            self._metadata = None
        else:
            self.schemas, self.channels = {}, {}
            for record in scan_records(self.path):
                if isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record

    def topic(self, channel: Channel) -> Topic:
        schema = self.schemas.get(channel.schema_id)
        return Topic(name=channel.topic, type=schema.name if schema else "",
                     offered_qos_profiles=channel.metadata.get("offered_qos_profiles", ""),
                     type_hash=channel.metadata.get("topic_type_hash", ""),
                     serialization_format=channel.message_encoding,
                     schema_encoding=schema.encoding if schema else "ros2msg")

    def message_counts(self) -> dict[str, int]:
        if self.complete and self.summary.statistics:
            counts = self.summary.statistics.channel_message_counts
            return {c.topic: counts.get(cid, 0) for cid, c in self.channels.items()}
        counts = {c.topic: 0 for c in self.channels.values()}
        for record in scan_records(self.path):
            if isinstance(record, Message):
                counts[self.channels[record.channel_id].topic] += 1
        return counts

    def metadata(self) -> list[Metadata]:
        """The file's metadata records (e.g. rosbag2's), complete files only."""
        if not self.complete:
            return []
        with open(self.path, "rb") as f:
            return list(make_reader(f).iter_metadata())

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[RecordedMessage]:
        """Messages in log-time order (file order for a cut-short file); times are inclusive-exclusive."""
        wanted = set(topics) if topics is not None else None
        if self.complete:
            with open(self.path, "rb") as f:
                for schema, channel, m in make_reader(f).iter_messages(
                        topics=wanted, start_time=start_ns, end_time=end_ns, log_time_order=True):
                    yield RecordedMessage(channel.topic, schema.name if schema else "", m.data, m.log_time,
                                          m.publish_time)
            return
        for record in scan_records(self.path):
            if isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                self.channels[record.id] = record
            elif isinstance(record, Message):
                channel = self.channels[record.channel_id]
                if wanted is not None and channel.topic not in wanted:
                    continue
                if (start_ns is not None and record.log_time < start_ns) or \
                        (end_ns is not None and record.log_time >= end_ns):
                    continue
                yield RecordedMessage(channel.topic, self.schemas[channel.schema_id].name, record.data,
                                      record.log_time, record.publish_time)


class BagReader:
    """A whole bag (directory or one file): topics, counts, and messages across its files in time order."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.files = [McapFileReader(p) for p in bag_files(self.path)]

    @property
    def topics(self) -> dict[str, Topic]:
        out = {}
        for f in self.files:
            for channel in f.channels.values():
                out.setdefault(channel.topic, f.topic(channel))
        return out

    def schema_texts(self) -> dict[str, str]:
        """Type name -> the schema text recorded for it (the full .msg definition)."""
        return {s.name: s.data.decode() for f in self.files for s in f.schemas.values()}

    def message_counts(self) -> dict[str, int]:
        total = {}
        for f in self.files:
            for topic, n in f.message_counts().items():
                total[topic] = total.get(topic, 0) + n
        return total

    def time_range(self) -> tuple[int, int]:
        """(first, last) log time in ns; from statistics when every file has them."""
        if all(f.complete and f.summary.statistics for f in self.files):
            stats = [f.summary.statistics for f in self.files if f.summary.statistics.message_count]
            if not stats:
                return 0, 0
            return min(s.message_start_time for s in stats), max(s.message_end_time for s in stats)
        times = [m.log_time for m in self.messages()]
        return (min(times), max(times)) if times else (0, 0)

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[RecordedMessage]:
        # Split files follow one another in time, so chaining them keeps log-time order.
        topics = list(topics) if topics is not None else None
        for f in self.files:
            yield from f.messages(topics, start_ns, end_ns)
