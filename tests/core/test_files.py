"""posepipe.core.files: a file is replaced whole or not at all."""

from __future__ import annotations

import os

import pytest

from posepipe.core.files import write_bytes_atomically


@pytest.mark.parametrize("fsync", [False, True])
def test_the_bytes_arrive_and_no_temporary_file_is_left(tmp_path, fsync):
    path = tmp_path / "record.mat"
    path.write_bytes(b"old")
    write_bytes_atomically(path, b"new bytes", fsync=fsync)
    assert path.read_bytes() == b"new bytes"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record.mat"]


def test_a_failed_write_keeps_the_old_file_and_removes_the_temporary_one(tmp_path, monkeypatch):
    path = tmp_path / "history.json"
    path.write_bytes(b"old")

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError, match="No space"):
        write_bytes_atomically(path, b"new")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["history.json"]


def test_the_rename_is_the_only_way_the_new_bytes_reach_the_path(tmp_path, monkeypatch):
    """Before the rename the path still holds the old bytes (a reader never sees a partial file)."""
    path = tmp_path / "model.pt"
    path.write_bytes(b"old")
    seen = []
    real_replace = os.replace

    def look_then_replace(src, dst):
        seen.append(path.read_bytes())
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", look_then_replace)
    write_bytes_atomically(path, b"new")
    assert seen == [b"old"] and path.read_bytes() == b"new"


def test_flushed_while_written_flushes_meanwhile_and_stops_with_the_block(tmp_path, monkeypatch):
    import threading
    import time

    from posepipe.core import files

    flushed = []
    monkeypatch.setattr(files.os, "fdatasync", lambda fd: flushed.append(fd))
    path = tmp_path / "out.bin"
    path.write_bytes(b"")
    with path.open("ab") as fh, files.flushed_while_written(path, every_s=0.01):
        for k in range(5):
            fh.write(bytes([k]) * 1000)
            fh.flush()
            time.sleep(0.02)
        assert flushed  # handed to the disk while the block still writes
    count = len(flushed)
    time.sleep(0.05)
    assert len(flushed) == count  # nothing after the block
    assert not [t for t in threading.enumerate() if t.name.startswith("posepipe-flush-")]
    assert path.read_bytes() == b"".join(bytes([k]) * 1000 for k in range(5))


def _meminfo_kib(name: str) -> int | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith(name + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def test_start_writeback_has_the_disk_write_the_range_without_waiting(tmp_path):
    """Bytes just written are only in memory (the kernel's ``Dirty`` count grows by them);
    start_writeback returns at once and the disk writes them meanwhile: ``Dirty`` falls back
    within seconds, long before the kernel would write them on its own (30 s or more). The
    file's bytes are unchanged. Skipped where the file system keeps no dirty pages (tmpfs)."""
    import time

    from posepipe.core.files import start_writeback

    size = 64 << 20
    data = os.urandom(1 << 20) * 64
    path = tmp_path / "big.bin"
    before = _meminfo_kib("Dirty")
    if before is None:
        pytest.skip("no /proc/meminfo here")
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        dirty = _meminfo_kib("Dirty")
        if dirty - before < (size >> 10) // 2:
            pytest.skip("writing left no dirty pages to count (tmpfs, or the kernel wrote them already)")
        start = time.monotonic()
        start_writeback(fh.fileno(), 0, size)
        returned = time.monotonic() - start
        deadline = start + 10.0
        while _meminfo_kib("Dirty") > dirty - (size >> 10) // 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _meminfo_kib("Dirty") <= dirty - (size >> 10) // 2, "the disk did not start on the bytes"
    assert returned < 5.0  # it does not wait for the disk (a generous bound: a slow disk may queue)
    assert path.read_bytes() == data


def test_start_writeback_on_what_has_no_pages_does_nothing(tmp_path):
    """A pipe, an empty range: no error, nothing changed."""
    from posepipe.core.files import start_writeback

    read, write = os.pipe()
    try:
        start_writeback(write, 0, 4096)
    finally:
        os.close(read)
        os.close(write)
    path = tmp_path / "small.bin"
    path.write_bytes(b"abc")
    with open(path, "rb+") as fh:
        start_writeback(fh.fileno(), 0, 0)
    assert path.read_bytes() == b"abc"
