"""posepipe.io.handover: encoded chunks from the workers to the writer, inline and through shard
files, arrive as they were sent, in order, and the files go away."""

from __future__ import annotations

import os

import pytest

from posepipe.core.errors import InputError
from posepipe.core.parallel import Runner
from posepipe.io import handover as H


def _chunks(item: int, n: int, length: int) -> list[bytes]:
    return [bytes([(item * 7 + k) % 251]) * (length + k) for k in range(n)]


def test_inline_hands_the_chunks_themselves():
    chunks = _chunks(1, 3, 10)
    handed = H.INLINE.put(chunks, "0000000")
    assert len(handed) == 3 and not handed.path
    with H.Receiver() as receiver, receiver.take(handed) as got:
        assert [bytes(c) for c in got] == chunks


def test_shard_round_trip_removes_the_file(tmp_path):
    handover = H.Handover("shard", str(tmp_path))
    chunks = _chunks(3, 4, 50)
    handed = handover.put(chunks, "0000003")
    assert handed.path.endswith("0000003.chunks") and os.path.exists(handed.path)
    with H.Receiver() as receiver, receiver.take(handed) as got:
        assert [bytes(c) for c in got] == chunks
    assert not os.path.exists(handed.path)


def test_a_missing_or_short_shard_is_one_error_naming_it(tmp_path):
    handed = H.Handover("shard", str(tmp_path)).put(_chunks(0, 2, 50), "0000000")
    with open(handed.path, "r+b") as fh:
        fh.truncate(60)
    with pytest.raises(InputError, match="0000000.chunks"), H.Receiver() as receiver:
        with receiver.take(handed):
            pass
    os.unlink(handed.path)
    with pytest.raises(InputError, match="not here"), H.Receiver() as receiver:
        with receiver.take(handed):
            pass


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_shard_that_fills_the_disk_is_removed_and_names_the_output(tmp_path):
    """A worker's shard write that meets a full disk (the shard's name links to ``/dev/full``)
    leaves no file behind, and its error names the output the shard was for: what the command
    line's one line names."""
    output = tmp_path / "jitter.h5.tmp"
    with H.handover_for(output, Runner(jobs=2, show_progress=False)) as handover:
        os.symlink("/dev/full", os.path.join(handover.folder, "0000004.chunks"))
        with pytest.raises(OSError) as caught:
            handover.put(_chunks(4, 3, 5000), "0000004")
        assert caught.value.filename == str(output) and caught.value.errno == 28
        assert os.listdir(handover.folder) == []


def test_handover_for_picks_the_mode_and_removes_its_folder(tmp_path):
    output = tmp_path / "crops.h5.tmp"
    with H.handover_for(output, Runner(jobs=1, show_progress=False)) as handover:
        assert handover.mode == "inline"
    with H.handover_for(output, Runner(jobs=2, show_progress=False)) as handover:
        assert handover.mode == "shard" and os.path.isdir(handover.folder)
        assert os.path.basename(handover.folder).startswith("crops.h5.tmp-handover-")
        folder = handover.folder
    assert not os.path.exists(folder)
    with H.handover_for(output, Runner(jobs=2, backend="threading", show_progress=False)) as handover:
        assert handover.mode == "inline"


# --------------------------------------------------------------------------- in place

def _placed_stack(path, n=5, size=8):
    import h5py

    from posepipe.io.image_stacks import create_image_stack, in_place_file_options, reserve_rows, row_bytes, row_offsets

    with h5py.File(path, "w", **in_place_file_options(size)) as fh:
        ds = create_image_stack(fh, "images", n, size, "none", in_place=True)
        offsets, nbytes = row_offsets(ds), row_bytes(ds)
    reserve_rows(path, offsets, nbytes)
    return offsets, nbytes


def test_in_place_writes_each_row_at_its_offset_and_hands_over_only_lengths(tmp_path):
    """Rows written in place, in any order and in two work items, read back through HDF5 as
    the images; what goes to the writer holds no image, only each row's length."""
    import h5py
    import numpy as np

    path = tmp_path / "stack.h5"
    offsets, nbytes = _placed_stack(path)
    assert nbytes == 8 * 8 * 3
    assert len(set(offsets.tolist())) == 5 and np.diff(np.sort(offsets)).min() >= nbytes  # rows never overlap
    assert (offsets % 4096 == 0).all()  # and no page holds two rows
    images = np.random.default_rng(3).integers(0, 256, (5, 8, 8, 3), dtype=np.uint8)
    handover = H.in_place(path)
    handed = [handover.put([images[4], images[1]], "0000000", offsets[[4, 1]]),
              handover.put([images[k] for k in (0, 2, 3)], "0000001", offsets[[0, 2, 3]])]
    assert all(h.stored and not h.chunks and not h.path for h in handed)
    assert [h.lengths for h in handed] == [(nbytes,) * 2, (nbytes,) * 3]
    with H.Receiver() as receiver, receiver.take(handed[1]) as got:
        assert list(got) == [None] * 3  # nothing left to store
    with h5py.File(path, "r") as fh:
        np.testing.assert_array_equal(fh["images"][()], images)


def test_in_place_starts_the_disk_on_the_span_of_the_rows_it_wrote(tmp_path, monkeypatch):
    """Each work item written in place has the disk start on its rows at once (one call over
    the span from its first row's offset to its last row's end, on the descriptor it wrote
    through), so that the writer's final fsync waits for little; the bytes are unchanged."""
    import h5py
    import numpy as np

    path = tmp_path / "stack.h5"
    offsets, nbytes = _placed_stack(path)
    started = []

    def noting(fd, offset, length):
        started.append((os.fstat(fd).st_ino, offset, length))

    monkeypatch.setattr(H, "start_writeback", noting)
    images = np.random.default_rng(4).integers(0, 256, (5, 8, 8, 3), dtype=np.uint8)
    handover = H.in_place(path)
    handover.put([images[3], images[1]], "0000000", offsets[[3, 1]])
    handover.put([images[k] for k in (0, 2, 4)], "0000001", offsets[[0, 2, 4]])
    handover.put([], "0000002", [])  # nothing written, nothing to start
    inode = os.stat(path).st_ino
    low, high = min(offsets[[3, 1]]), max(offsets[[3, 1]])
    assert started == [(inode, low, high + nbytes - low), (inode, offsets[0], offsets[4] + nbytes - offsets[0])]
    with h5py.File(path, "r") as fh:
        np.testing.assert_array_equal(fh["images"][()], images)


def test_in_place_into_a_missing_output_is_one_error_naming_it(tmp_path):
    with pytest.raises(InputError, match="not here") as caught:
        H.in_place(tmp_path / "gone.h5").put([b"x" * 4], "0000000", [0])
    assert "gone.h5" in str(caught.value)
    with pytest.raises(ValueError, match="2 chunks for 1 offsets"):
        H.in_place(tmp_path / "gone.h5").put([b"x", b"y"], "0000000", [0])


def test_an_in_place_stack_is_uncompressed_and_of_a_fixed_size(tmp_path):
    import h5py

    from posepipe.io.image_stacks import create_image_stack

    with h5py.File(tmp_path / "s.h5", "w") as fh:
        with pytest.raises(ValueError, match="uncompressed"):
            create_image_stack(fh, "a", 3, 8, "lz4", in_place=True)
        with pytest.raises(ValueError, match="fixed size"):
            create_image_stack(fh, "b", 3, 8, "none", resizable=True, in_place=True)


def test_a_stream_in_place_writes_each_chunk_as_it_is_added(tmp_path):
    """``Handover.stream``: in place, a chunk is in the output as soon as it is added (the
    worker need not hold the work item's chunks), and the stream hands over what ``put`` would."""
    import numpy as np

    path = tmp_path / "stack.h5"
    offsets, nbytes = _placed_stack(path)
    images = np.random.default_rng(5).integers(0, 256, (5, 8, 8, 3), dtype=np.uint8)
    order = [2, 0, 4]
    with H.in_place(path).stream("0000000", offsets[order]) as stream:
        for done, k in enumerate(order):
            stream.add(images[k])
            with open(path, "rb") as fh:  # read through a descriptor of its own, before the stream ends
                for j in order[:done + 1]:
                    fh.seek(int(offsets[j]))
                    assert fh.read(nbytes) == images[j].tobytes()
    assert stream.handed == H.Handed(lengths=(nbytes,) * 3, stored=True)


def test_a_stream_with_too_few_or_too_many_chunks_is_refused(tmp_path):
    path = tmp_path / "stack.h5"
    offsets, nbytes = _placed_stack(path)
    with pytest.raises(ValueError, match="1 chunks for 2 offsets"):
        with H.in_place(path).stream("0000000", offsets[:2]) as stream:
            stream.add(b"x" * nbytes)
    with pytest.raises(ValueError, match="more chunks than the 1 offsets"):
        with H.in_place(path).stream("0000000", offsets[:1]) as stream:
            stream.add(b"x" * nbytes)
            stream.add(b"y" * nbytes)


def test_a_shard_stream_appends_each_chunk_and_leaves_no_shard_after_an_error(tmp_path):
    """Into a shard, each chunk is appended as it is added; an error inside the block (a photo
    that cannot be decoded, say) removes the shard written so far; the error goes on."""
    handover = H.Handover("shard", str(tmp_path), output=str(tmp_path / "out.h5"))
    chunks = _chunks(6, 3, 40_000)
    with handover.stream("0000006") as stream:
        for done, chunk in enumerate(chunks):
            stream.add(chunk)
            assert os.path.getsize(tmp_path / "0000006.chunks") == sum(map(len, chunks[:done + 1]))
    with H.Receiver() as receiver, receiver.take(stream.handed) as got:
        assert [bytes(c) for c in got] == chunks
    with pytest.raises(InputError, match="cannot decode"):
        with handover.stream("0000007") as stream:
            stream.add(chunks[0])
            raise InputError("cannot decode")
    assert not os.path.exists(tmp_path / "0000007.chunks")
