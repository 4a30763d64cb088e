"""Rewrite an MCAP file that lacks its end (a recorder killed with SIGKILL) as a whole file with a summary.

Everything up to the last complete chunk is kept: schemas, channels with their QoS metadata, and messages
with their original times.
"""
from pathlib import Path

from mcap.records import Channel, Message, Schema

from bag.reader import scan_records
from bag.writer import McapFile, Topic, WriterConfig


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
                                channel.metadata.get("topic_type_hash", ""), channel.message_encoding))
            out.write(channel.topic, record.data, record.log_time, record.publish_time)
    out.close()
    return out.stats.message_count
