"""What two posted MCAP files must share to count as the same output, and the joint stream's message
class as Google's protobuf builds it from the file's schema data (an independent decoder)."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from mcap.reader import make_reader

from modpkm_cnc.output.mcap_writer import JOINT_SCHEMA_NAME, joint_batch_descriptor


def content(path: Path) -> tuple[list, list, list]:
    """Every message in file order, the metadata less what differs between two posts (compute time,
    output name), the attachments."""
    reader = make_reader(io.BytesIO(Path(path).read_bytes()))
    messages = [(c.topic, c.metadata, s.name if s else None, m.log_time, m.publish_time, m.sequence, m.data)
                for s, c, m in reader.iter_messages(log_time_order=False)]
    metadata = [(m.name, {k: v for k, v in m.metadata.items() if k not in ("compute_time_s", "output")})
                for m in reader.iter_metadata()]
    return messages, metadata, [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]


def batch_class():
    """modpkm.JointStreamBatch as Google's protobuf builds it from our schema data (skips without it)."""
    descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(joint_batch_descriptor()).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(JOINT_SCHEMA_NAME))
