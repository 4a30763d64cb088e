"""Rewrite what a killed recorder (SIGKILL) left as whole files with summaries.

Everything up to the last complete chunk is kept: schemas, channels with their QoS metadata, and messages
with their original times. A single file becomes a single file; a bag directory (its metadata.yaml missing or
stale) becomes a new bag directory with one file and a fresh metadata.yaml.
"""
from pathlib import Path

from mcap.records import Channel, Message, Schema

from bag.reader import BagReader, scan_records
from bag.writer import BagWriter, McapFile, Topic, WriterConfig


def recover(src: str | Path, dst: str | Path, config: WriterConfig = WriterConfig()) -> int:
    """Copy src's readable messages into a new complete file dst; returns the number of messages kept."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("recover writes a new file: give an output path other than the input")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    schema_text = {}
    out = McapFile(dst, config, schema_text=lambda type_name: schema_text[type_name])
    for record in scan_records(src):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels[record.channel_id]
            schema = schemas[channel.schema_id]
            schema_text[schema.name] = schema.data.decode()
            out.add_topic(Topic(channel.topic, schema.name, channel.metadata.get("offered_qos_profiles", ""),
                                channel.metadata.get("topic_type_hash", ""), channel.message_encoding,
                                schema.encoding))
            out.write(channel.topic, record.data, record.log_time, record.publish_time)
    out.close()
    return out.stats.message_count


def recover_bag(src: str | Path, dst: str | Path, config: WriterConfig = WriterConfig()) -> int:
    """Copy every readable message of a bag directory into a new bag directory dst; returns the count."""
    reader = BagReader(src)
    texts = reader.schema_texts()
    with BagWriter(dst, config, schema_text=lambda type_name: texts[type_name]) as out:
        for topic in reader.topics.values():
            out.add_topic(topic)
        for m in reader.messages():
            out.write(m.topic, m.data, m.log_time, m.publish_time)
        return out.message_count()
