"""GatheredRows: rows added a few at a time come out in blocks, in order, every column alike."""

import numpy as np
import pytest

from posepipe.io.gathered_rows import GatheredRows


def test_rows_come_out_in_blocks_in_the_order_they_were_added():
    rng = np.random.default_rng(5)
    sizes = rng.integers(1, 9, 40)
    rows = GatheredRows(("value", "name", "matrix"))
    added = {"value": [], "name": [], "matrix": []}
    taken = {"value": [], "name": [], "matrix": []}
    for n in sizes:
        values = {"value": rng.normal(size=n), "name": np.array([f"r{rows.count + i}" for i in range(n)], dtype=object),
                  "matrix": rng.normal(size=(n, 3, 3))}
        rows.add(values, int(n))
        for key in added:
            added[key].append(values[key])
        end = rows.blocks_end(16)
        assert (end - 0) % 16 == 0 and rows.written <= end <= rows.count
        if end > rows.written:
            for key, block in rows.take(end).items():
                assert len(block) % 16 == 0
                taken[key].append(block)
    assert rows.count == int(sizes.sum()) and rows.count - rows.written < 16
    if rows.count > rows.written:
        for key, block in rows.take(rows.count).items():
            taken[key].append(block)
    for key in added:
        together = np.concatenate(taken[key])
        assert together.dtype == added[key][0].dtype
        assert np.array_equal(together, np.concatenate(added[key]))


def test_a_short_column_and_rows_not_gathered_are_refused():
    rows = GatheredRows(("a", "b"))
    with pytest.raises(ValueError, match="column b: 2 rows, not 3"):
        rows.add({"a": np.zeros(3), "b": np.zeros(2)}, 3)
    rows.add({"a": np.zeros(3), "b": np.zeros(3)}, 3)
    assert rows.blocks_end(4) == 0  # less than a block gathered
    with pytest.raises(ValueError, match="cannot take rows 0 to 4 of 3"):
        rows.take(4)
    assert set(rows.take(3)) == {"a", "b"} and rows.written == 3
    with pytest.raises(ValueError, match="cannot take rows 3 to 3"):
        rows.take(3)
