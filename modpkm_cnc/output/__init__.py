"""Output stage: the MCAP joint stream (writer and reader)."""

from modpkm_cnc.output.mcap_reader import (
    JointBatch,
    JointStream,
    iter_joint_batches,
    read_attachments,
    read_joint_stream,
    read_metadata,
)
from modpkm_cnc.output.mcap_writer import JointStreamWriter

__all__ = [
    "JointBatch", "JointStream", "JointStreamWriter", "iter_joint_batches", "read_attachments",
    "read_joint_stream", "read_metadata",
]
