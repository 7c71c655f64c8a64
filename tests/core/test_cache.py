"""posepipe.core.cache: the digest cache, and the stamp that keeps a rerun from redoing a stage.

The digest cache's shortcut (README, Cache): a file whose size and mtime are unchanged is not
re-hashed; a changed size or mtime is. Oracle: hashlib's SHA-256 of the file's bytes
(helpers.digests). The test proves the shortcut by cheating it: new bytes written with the old
size and the old mtime (os.utime) still get the old digest, from the table in
``.posepipe/digests.json``.

The stamp (toy stages): a rerun with the same key does nothing; each change of the key (a
manifest key, an input file, the stage version, an upstream output) is a stated reason to rerun.
"""

from __future__ import annotations

import os
import pickle

import h5py

from posepipe.core.cache import DigestCache
from posepipe.core.executor import execute_stage, plan_stage

from helpers.digests import file_digest


def test_unchanged_size_and_mtime_skip_rehashing_a_changed_one_does_not(tmp_path):
    workdir, data = tmp_path / "work", tmp_path / "input.bin"
    data.write_bytes(b"a" * 1000)
    old = os.stat(data)
    cache = DigestCache(workdir)
    assert cache.file_digest(data) == file_digest(data)
    cache.save()
    assert (workdir / ".posepipe" / "digests.json").is_file()
    original = file_digest(data)

    # same size, same mtime, other bytes: the stored digest (not re-hashed), also in a new process's cache
    data.write_bytes(b"b" * 1000)
    os.utime(data, ns=(old.st_atime_ns, old.st_mtime_ns))
    assert DigestCache(workdir).file_digest(data) == original != file_digest(data)

    # same size, other mtime: re-hashed
    os.utime(data, ns=(old.st_atime_ns, old.st_mtime_ns + 1_000_000))
    fresh = DigestCache(workdir)
    assert fresh.file_digest(data) == file_digest(data) != original

    # other size, the old mtime: re-hashed
    data.write_bytes(b"c" * 999)
    os.utime(data, ns=(old.st_atime_ns, old.st_mtime_ns))
    assert DigestCache(workdir).file_digest(data) == file_digest(data)


def test_without_a_workdir_nothing_is_stored_and_digests_are_exact(tmp_path):
    data = tmp_path / "x.bin"
    data.write_bytes(os.urandom(3 << 20))  # over the 1 MiB read block
    cache = DigestCache(None)
    assert cache.file_digest(data) == file_digest(data)
    cache.save()
    assert not (tmp_path / ".posepipe").exists()


def test_a_folders_digests_and_memo_keys_equal_each_files_own_through_links(tmp_path):
    """tree_digests resolves the folder once: its memo keys must be the resolved paths that
    file_digest computes file by file, for plain files, a linked file, a file below a linked
    folder (not entered, as before) and a folder reached through a link."""
    real = tmp_path / "real"
    (real / "sub").mkdir(parents=True)
    (real / "a.bin").write_bytes(b"a" * 10)
    (real / "sub" / "b.bin").write_bytes(b"b" * 20)
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "deep").mkdir(parents=True)
    (elsewhere / "c.bin").write_bytes(b"c" * 30)
    (elsewhere / "deep" / "d.bin").write_bytes(b"d")
    (real / "linked.bin").symlink_to(elsewhere / "c.bin")
    (real / "linked_dir").symlink_to(elsewhere / "deep")
    (tmp_path / "via_link").symlink_to(real)

    by_tree = DigestCache(tmp_path / "w1")
    digests = by_tree.tree_digests(tmp_path / "via_link")
    assert digests == {"a.bin": file_digest(real / "a.bin"), "sub/b.bin": file_digest(real / "sub" / "b.bin"),
                       "linked.bin": file_digest(elsewhere / "c.bin")}
    by_file = DigestCache(tmp_path / "w2")
    for rel in digests:
        by_file.file_digest(tmp_path / "via_link" / rel)
    assert by_tree._table == by_file._table
    assert str(elsewhere / "c.bin") in by_tree._table  # the link's target, not the link


def test_a_folders_digests_leave_out_its_own_stamp_and_the_temporaries_only(tmp_path):
    """The folder's own stamp (at its top) and the executor's temporary files are no content;
    a file of the stamp's name deeper down, or a temporary's name as a folder, is."""
    from posepipe.core.cache import STAMP_FILE

    top = tmp_path / "out"
    (top / "sub" / "deeper").mkdir(parents=True)
    (top / ".posepipe-tmp-folder").mkdir()
    files = {"a.bin": b"a", f"sub/{STAMP_FILE}": b"{}", "sub/deeper/b.bin": b"bb", ".posepipe-tmp-folder/c.bin": b"c"}
    for rel, data in files.items():
        (top / rel).write_bytes(data)
    (top / STAMP_FILE).write_bytes(b"{}")
    (top / "sub" / ".posepipe-tmp-x.h5-123").write_bytes(b"half")
    digests = DigestCache(None).tree_digests(top)
    assert digests == {rel: file_digest(top / rel) for rel in files}


# --------------------------------------------------------------------------- stamps and reasons

def test_rerun_does_nothing_and_reasons(toy, workdir):
    first = execute_stage("toy-source", workdir)
    assert not first.skipped and first.reasons == ["missing output"]
    before = file_digest(first.output)
    mtime = first.output.stat().st_mtime_ns
    second = execute_stage("toy-source", workdir)
    assert second.skipped
    assert first.output.stat().st_mtime_ns == mtime and file_digest(first.output) == before

    plan = plan_stage("toy-source", workdir, {"count": 6})
    assert plan.reasons == ["changed manifest key count"]
    assert [(r.kind, r.subject) for r in plan.reasons] == [("changed-key", "count")]
    (workdir / "input.txt").write_text("hello again")
    plan = plan_stage("toy-source", workdir)
    assert plan.reasons == ["changed input file text"]
    assert [(r.kind, r.subject) for r in plan.reasons] == [("changed-input-file", "text")]
    # reasons travel to worker processes and back with their kind
    again = pickle.loads(pickle.dumps(plan.reasons))
    assert again == plan.reasons and [(r.kind, r.subject) for r in again] == [("changed-input-file", "text")]


def test_effective_manifest_is_stored_in_hdf5(toy, workdir):
    import json

    out = execute_stage("toy-source", workdir, {"count": 3}).output
    with h5py.File(out, "r") as fh:
        assert json.loads(fh.attrs["posepipe.manifest"]) == {"count": 3, "seed": 0, "text": "", "mode": "fast"}
        assert fh.attrs["posepipe.stage"] == "toy-source"


def test_new_stage_version_is_a_reason(toy, workdir):
    import dataclasses

    execute_stage("toy-source", workdir)
    bumped = dataclasses.replace(toy.TOY_SOURCE, version=2)
    assert plan_stage(bumped, workdir).reasons == ["new stage version (1 -> 2)"]


def test_upstream_change_reruns_downstream(toy, workdir):
    execute_stage("toy-source", workdir)
    execute_stage("toy-square", workdir)
    assert execute_stage("toy-square", workdir).skipped
    execute_stage("toy-source", workdir, {"seed": 1})
    plan = plan_stage("toy-square", workdir)
    assert plan.reasons == ["changed input file numbers"]


def test_truncated_stamped_output_is_not_trusted(toy, workdir):
    out = execute_stage("toy-source", workdir).output
    data = out.read_bytes()
    out.write_bytes(data[: len(data) // 2])
    plan = plan_stage("toy-source", workdir)
    assert not plan.up_to_date and plan.stamp_error


def test_a_key_added_with_its_neutral_value_keeps_older_outputs_up_to_date(toy, workdir):
    """A stage that gained a manifest key after an output was made: with ``Stage.neutral`` holding
    the key's default the output stays up to date until the key is set to something else; without
    it the output is stale, and status and the reasons say the key is new."""
    import dataclasses

    from posepipe.cli.app import status_of
    from posepipe.core.cache import DigestCache

    execute_stage("toy-source", workdir)
    defaults = toy.TOY_SOURCE.defaults

    def grown(neutral):
        return dataclasses.replace(toy.TOY_SOURCE, defaults=lambda v: {**defaults(v), "extra": {"gain": 0.0}},
                                   neutral=neutral)

    kept = grown({"extra.gain": 0.0})
    assert plan_stage(kept, workdir).up_to_date
    assert plan_stage(kept, workdir, {"extra.gain": 0}).up_to_date  # 0 is 0.0
    assert plan_stage(kept, workdir, {"extra.gain": 2.0}).reasons == ["changed manifest key extra.gain"]
    plain = grown({})
    plan = plan_stage(plain, workdir)
    assert plan.reasons == ["new manifest key extra (the stage gained it after this output was made)"]
    assert [(r.kind, r.subject) for r in plan.reasons] == [("new-key", "extra")]
    assert status_of(plain, plan, workdir, DigestCache(workdir))[0] == "stale"
    # an output made with the key set is keyed by it, and by nothing else the key-less output lacked
    execute_stage(kept, workdir, {"extra.gain": 2.0})
    assert plan_stage(kept, workdir, {"extra.gain": 2.0}).up_to_date
    assert plan_stage(kept, workdir).reasons == ["changed manifest key extra.gain"]
