"""What a bag holds, in the form of `ros2 bag info`."""
import datetime
from dataclasses import dataclass
from pathlib import Path

from bag.reader import BagReader
from bag.writer import Topic


@dataclass
class BagInfo:
    files: list[Path]
    size_bytes: int
    start_ns: int
    end_ns: int
    message_count: int
    topics: list[tuple[Topic, int]]
    """(topic, message count), sorted by name."""
    complete: bool
    """False when a file lacks its summary (cut short: see `precontrol-bag recover`)."""

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9


def bag_info(path: str | Path) -> BagInfo:
    reader = BagReader(path)
    counts = reader.message_counts()
    start, end = reader.time_range()
    topics = [(t, counts.get(name, 0)) for name, t in sorted(reader.topics.items())]
    return BagInfo(files=[f.path for f in reader.files], size_bytes=sum(f.path.stat().st_size for f in reader.files),
                   start_ns=start, end_ns=end, message_count=sum(counts.values()), topics=topics,
                   complete=all(f.complete for f in reader.files))


def _stamp(ns: int) -> str:
    t = datetime.datetime.fromtimestamp(ns / 1e9, tz=datetime.timezone.utc)
    return f"{t:%b %d %Y %H:%M:%S}.{ns % 10**9:09d} ({ns // 10**9}.{ns % 10**9:09d})"


def format_info(info: BagInfo) -> str:
    width = max((len(t.name) for t, _ in info.topics), default=0)
    lines = [
        f"Files:             {', '.join(p.name for p in info.files)}",
        f"Bag size:          {info.size_bytes / 2**20:.1f} MiB",
        "Storage id:        mcap",
        f"Duration:          {info.duration_s:.9f}s",
        f"Start:             {_stamp(info.start_ns)}",
        f"End:               {_stamp(info.end_ns)}",
        f"Messages:          {info.message_count}",
    ]
    for i, (t, n) in enumerate(info.topics):
        label = "Topic information: " if i == 0 else " " * 19
        lines.append(f"{label}Topic: {t.name:<{width}} | Type: {t.type} | Count: {n} | "
                     f"Serialization Format: {t.serialization_format}")
    if not info.complete:
        lines.append("Warning:           a file lacks its summary (cut short); counts are up to its last "
                     "complete chunk. Rewrite it with: precontrol-bag recover IN OUT")
    return "\n".join(lines)
