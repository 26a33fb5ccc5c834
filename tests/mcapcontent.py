"""What two posted MCAP files must share to count as the same output."""

from __future__ import annotations

import io
from pathlib import Path

from mcap.reader import make_reader


def content(path: Path) -> tuple[list, list, list]:
    """Every message in file order, the metadata less what differs between two posts (compute time,
    output name), the attachments."""
    reader = make_reader(io.BytesIO(Path(path).read_bytes()))
    messages = [(c.topic, c.metadata, s.name if s else None, m.log_time, m.publish_time, m.sequence, m.data)
                for s, c, m in reader.iter_messages(log_time_order=False)]
    metadata = [(m.name, {k: v for k, v in m.metadata.items() if k not in ("compute_time_s", "output")})
                for m in reader.iter_metadata()]
    return messages, metadata, [(a.name, a.media_type, a.data) for a in reader.iter_attachments()]
