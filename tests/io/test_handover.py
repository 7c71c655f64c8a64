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
