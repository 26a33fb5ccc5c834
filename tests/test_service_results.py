"""The shared-folder result store of the service (service/results.py)."""

from __future__ import annotations

from modpkm_cnc.service.results import FolderResults


def test_a_discarded_attempt_leaves_no_folder_behind_but_keeps_others(tmp_path):
    store = FolderResults(tmp_path)
    out = store.output_path("job1", "a1")
    out.write_bytes(b"partial")
    store.discard("job1", out)
    assert list(tmp_path.iterdir()) == []  # a cancelled job leaves nothing
    kept = store.output_path("job2", "a1")
    kept.write_bytes(b"done")
    second = store.output_path("job2", "a2")
    store.discard("job2", second)  # never written: nothing to remove, the other attempt stays
    assert store.open("job2", "a1.mcap") == kept and kept.read_bytes() == b"done"
