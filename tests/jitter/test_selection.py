"""posepipe.jitter.selection: the selected crops' work items are made when asked for, not held
(the jitter stage's memory is bounded by the items in flight), and the Runner reads a Sequence of
items as it goes."""

from __future__ import annotations

import pickle

from posepipe.core.parallel import Runner
from posepipe.jitter import selection as S
from posepipe.testing.jitter_fixture import FixtureObject, write_fixture

OBJECTS = [FixtureObject(azimuth=30.0, elevation=10.0, theta=0.0),
           FixtureObject(azimuth=200.0, elevation=20.0, theta=5.0, px=150.0, py=130.0),
           FixtureObject(azimuth=80.0, elevation=5.0, split="val")]


def _counting(monkeypatch) -> list:
    made: list = []
    original = S._work_item

    def counted(crop, obj, crops, objects):
        made.append(crop)
        return original(crop, obj, crops, objects)

    monkeypatch.setattr(S, "_work_item", counted)
    return made


def test_items_are_made_when_asked_for(tmp_path, monkeypatch):
    write_fixture(tmp_path, OBJECTS, crop_size=32)
    made = _counting(monkeypatch)
    selection = S.select_crops(tmp_path / "crops.h5", tmp_path / "annotations.h5", splits=[], need_images=True)
    assert len(selection.items) == 3 and made == []  # none made by the selection itself
    item = selection.items[1]
    assert made == [1] and item.crop == 1 and item.split == "train" and item.viewpoint.azimuth == 200.0
    assert [i.crop for i in selection.items.pick([2, 0])] == [2, 0]
    assert [i.crop for i in selection.items[1:]] == [1, 2]
    again = pickle.loads(pickle.dumps(selection.items[2]))  # the process pool's jobs
    assert again.crop == 2 and again.viewpoint == selection.items[2].viewpoint
    pairs = S.Paired("params", selection.items)
    assert len(pairs) == 3 and pairs[0][0] == "params" and pairs[2][1].crop == 2


def test_the_runner_reads_a_sequence_as_it_goes(tmp_path, monkeypatch):
    write_fixture(tmp_path, OBJECTS, crop_size=32)
    selection = S.select_crops(tmp_path / "crops.h5", tmp_path / "annotations.h5", splits=[])
    made = _counting(monkeypatch)
    results = Runner(jobs=1, show_progress=False).map(lambda item: item.crop, selection.items)
    assert next(results) == 0 and made == [0]  # the second item is not made before it is needed
    assert list(results) == [1, 2] and made == [0, 1, 2]
