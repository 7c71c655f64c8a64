"""JitterWriter: rows in order across chunk boundaries, and memory that does not grow with the rows."""

import ctypes

import h5py
import numpy as np
import pytest

from posepipe.geometry.camera import Viewpoint
from posepipe.jitter import writer as jitter_writer
from posepipe.jitter.homographies import CropFrame, SampleSet, jitter_targets
from posepipe.jitter.worker import ItemResult, WorkItem
from posepipe.jitter.writer import COLUMNS, JitterWriter


def _result(obj: int, n: int) -> ItemResult:
    rng = np.random.default_rng(obj)
    offsets = np.zeros((n, 3))
    offsets[:, 0] = rng.uniform(-2, 2, n)
    flips = np.arange(n) % 2 == 1
    samples = SampleSet(homography=rng.normal(size=(n, 3, 3)), jitter_homography=np.zeros((n, 3, 3)),
                        frame=np.zeros((n, 3, 3)), offset=offsets, flip=flips,
                        targets=jitter_targets(10.0 * obj % 360, 5.0, 1.0, offsets, flips))
    item = WorkItem(crop=obj, object=obj + 100, cls=("car", "chair")[obj % 2], split="train", cad_index=1,
                    viewpoint=Viewpoint(10.0, 5.0, 1.0, 5.0, 1000.0, 2000.0, 100.0, 80.0),
                    image_size=(200, 160), crop_frame=CropFrame.of_crop(np.eye(3), 48))
    return ItemResult(item=item, samples=samples)


def test_rows_are_the_samples_in_order_and_only_whole_chunks_wait_for_flush(tmp_path, monkeypatch):
    monkeypatch.setattr(jitter_writer, "ROW_CHUNK", 16)
    results = [_result(k, n) for k, n in enumerate([5, 11, 0, 16, 3, 40, 1, 7])]
    path = tmp_path / "jitter.h5"
    with JitterWriter.create(path, 48, materialize=False) as writer:
        for result in results:
            writer.add(result)
            # the columns in the file end on a chunk boundary; the rest of the rows wait
            assert writer.written % 16 == 0 and 0 <= writer.count - writer.written < 16
            assert all(ds.shape[0] == writer.written for ds in writer.datasets.values())
        writer.flush()
        assert writer.written == writer.count == sum(len(r) for r in results)
    with h5py.File(path, "r") as fh:
        assert np.array_equal(fh["object"][()], np.concatenate([np.full(len(r), r.item.object) for r in results]))
        assert [s.decode() for s in fh["class"][()]] == [r.item.cls for r in results for _ in range(len(r))]
        assert np.array_equal(fh["homography"][()], np.concatenate([r.samples.homography for r in results]))
        for name in COLUMNS:
            if name in results[0].samples.targets:
                assert np.array_equal(fh[name][()], np.concatenate([r.samples.targets[name] for r in results]))


def _malloc_in_use() -> int:
    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                     "keepcost")]
    try:
        mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        pytest.skip("needs glibc's mallinfo2 to read the C heap's use")
    mallinfo2.restype = MallInfo2
    info = mallinfo2()
    return int(info.uordblks + info.hblkhd)


def test_memory_does_not_grow_with_the_rows_written(tmp_path):
    # 270,000 rows: HDF5's chunk cache (8 MiB an open dataset in HDF5 2.0) would keep about
    # 80 MiB of the columns' chunks; the writer keeps none, so the C heap stays where it was
    results = [_result(k, 90) for k in range(8)]
    with JitterWriter.create(tmp_path / "jitter.h5", 48, materialize=False) as writer:
        for k in range(200):
            writer.add(results[k % len(results)])
        before = _malloc_in_use()
        for k in range(3000):
            writer.add(results[k % len(results)])
        grown = _malloc_in_use() - before
        writer.flush()
    assert grown < 16 * 2**20, f"the C heap grew by {grown / 2**20:.0f} MiB while writing 270,000 rows"
