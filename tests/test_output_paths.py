"""Where outputs go and what they never overwrite, bad input files of the readers, and a post stopped by
SIGTERM or a full disk: the output is either the whole new file or the old one, nothing else."""

from __future__ import annotations

import errno
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from modpkm_cnc.cli import main
from modpkm_cnc.errors import ModpkmError
from modpkm_cnc.output import read_joint_stream
from modpkm_cnc.output.mcap_file import McapWriter
from modpkm_cnc.output.verify import load
from modpkm_cnc.planning import post

SAMPLES = Path(__file__).resolve().parent.parent / "gcode_samples"
PROGRAM = "G21 G90 G94\nG0 X0 Y0 Z0\nG1 X20 F3000\nG1 Y20\nM2\n"


def _post(path, out, **kw):
    return post(path, "biglide3", out, **kw)


@pytest.fixture
def program(tmp_path):
    path = tmp_path / "p.ngc"
    path.write_text(PROGRAM)
    return path


def test_a_fifo_at_the_output_is_refused_and_left_as_it_was(tmp_path, program):
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    with pytest.raises(ModpkmError, match="not a regular file"):
        _post(program, fifo)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and not list(tmp_path.glob(".*.part"))


def test_the_input_is_never_the_output(tmp_path, program):
    link = tmp_path / "link.ngc"
    link.symlink_to(program.name)
    for out in (program, link, tmp_path / "." / "p.ngc"):
        with pytest.raises(ModpkmError, match="is the input"):
            _post(program, out)
        assert program.read_text() == PROGRAM
    _post(program, tmp_path / "a.mcap")
    for args in (["export", str(tmp_path / "a.mcap"), "--csv", str(tmp_path / "a.mcap")],
                 ["view", str(tmp_path / "a.mcap"), "-o", str(tmp_path / "a.mcap")]):
        assert main(args) == 2
        assert load(tmp_path / "a.mcap").t.size > 0  # still the posted file


def test_a_folder_or_an_empty_path_is_refused_before_any_work(tmp_path, program, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for out in (tmp_path, ""):
        with pytest.raises(ModpkmError, match="is a folder"):
            _post(program, out)


def test_a_symlinked_output_keeps_the_link_and_the_old_file_keeps_its_mode(tmp_path, program):
    target = tmp_path / "kept.mcap"
    target.write_bytes(b"old")
    target.chmod(0o600)
    link = tmp_path / "link.mcap"
    link.symlink_to(target.name)
    _post(program, link)
    assert link.is_symlink() and os.readlink(link) == target.name
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o600
    assert read_joint_stream(target).t.size > 0


def test_a_full_disk_is_an_error_and_leaves_the_old_output(tmp_path, program, monkeypatch):
    out = tmp_path / "o.mcap"
    out.write_bytes(b"old")
    written = []

    def full(self, data):
        written.append(len(data))
        if sum(written) > 200_000:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, data)

    real = McapWriter._write
    monkeypatch.setattr(McapWriter, "_write", full)
    with pytest.raises(ModpkmError, match="cannot write: No space left on device"):
        post(SAMPLES / "contour3.ngc", "biglide3", out)
    assert out.read_bytes() == b"old" and not list(tmp_path.glob(".*.part"))


@pytest.mark.parametrize("content, expected", [
    (b"", "empty file"), (b"garbage", "does not begin with the MCAP magic"),
    (b"\x89MCAP0\r\n\x01\x02", "not a complete MCAP file"),
])
def test_readers_name_what_is_wrong_with_a_file(tmp_path, content, expected, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    for reader in (load, read_joint_stream):
        with pytest.raises(ModpkmError, match=expected):
            reader(bad)
    assert main(["verify", str(bad)]) == 2
    assert expected in capsys.readouterr().err


def test_a_file_cut_short_is_not_complete(tmp_path, program):
    _post(program, tmp_path / "a.mcap")
    data = (tmp_path / "a.mcap").read_bytes()
    for size in (9, 20, len(data) // 2, len(data) - 1):
        (tmp_path / "cut.mcap").write_bytes(data[:size])
        with pytest.raises(ModpkmError, match="not a complete MCAP file"):
            load(tmp_path / "cut.mcap")


@pytest.mark.slow
@pytest.mark.parametrize("sig, code, said", [(signal.SIGTERM, 143, b"terminated"),
                                             (signal.SIGINT, 130, b"interrupted")])
def test_a_stopped_post_removes_its_temporary_file_and_stops_the_planners(tmp_path, sig, code, said):
    """contour3 at 0.2 % feed (15 M samples) on 2 planner processes, stopped once its temporary file
    grows: a planner killed while sending a result once left the pool's manager thread waiting forever
    for the rest of the message, and the process hung at exit."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    (tmp_path / "o.mcap").write_bytes(b"old")
    proc = subprocess.Popen([sys.executable, "-m", "modpkm_cnc", "post", str(SAMPLES / "contour3.ngc"),
                             "-m", "biglide3", "-o", str(tmp_path / "o.mcap"), "--feed-override", "0.002",
                             "--jobs", "2"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    children: list[int] = []
    while not (children and any(p.stat().st_size > 1_000_000 for p in tmp_path.glob(".*.part"))):
        assert proc.poll() is None and time.monotonic() < deadline, "the post ended before it was stopped"
        time.sleep(0.05)
        children = _children(proc.pid)
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == code and said in err and b"Traceback" not in err
    assert (tmp_path / "o.mcap").read_bytes() == b"old" and not list(tmp_path.glob(".*.part"))
    time.sleep(0.5)
    assert not [pid for pid in children if Path(f"/proc/{pid}").exists()
                and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()]


def _children(pid: int) -> list[int]:
    found = []
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line)
        except OSError:
            continue
        if fields.get("PPid", "").strip() == str(pid):
            found.append(int(status.parent.name))
    return found
