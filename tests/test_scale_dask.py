"""Scaling out: the data stages on a dask.distributed LocalCluster write the bytes of ``--jobs 1``.

One loopback cluster (2 worker processes, one thread each) for the module; the synthetic
chain is built once with ``--jobs 1``, then each stage is rerun (``force``) on the cluster in
the same work directory (outputs hold absolute paths, so the same directory is needed for
byte equality) and its output compared file by file.
"""

from __future__ import annotations

import pytest

import reliability_helpers as rh
from posepipe.execute import execute_stage, plan_stage
from posepipe.runner import Runner

distributed = pytest.importorskip("distributed")

DASK_STAGES = ["synth-pascal3d", "synth-renderforcnn", "prepare-pascal3d", "prepare-renderforcnn", "crop", "jitter"]


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=50) as local:
        yield local


@pytest.fixture(scope="module")
def client(cluster):
    with distributed.Client(cluster.scheduler_address, set_as_default=False) as watcher:
        yield watcher


@pytest.fixture(scope="module")
def one_job(tmp_path_factory):
    """The chain up to jitter with ``--jobs 1``, and every output's digests."""
    workdir = tmp_path_factory.mktemp("dask") / "work"
    rh.build_chain(workdir, "jitter")
    digests = {name: rh.output_digests(rh.stage_output(name, workdir)) for name in DASK_STAGES}
    return workdir, digests


def dask_runner(cluster) -> Runner:
    return Runner(backend="dask", scheduler=cluster.scheduler_address, show_progress=False)


@pytest.mark.parametrize("name", DASK_STAGES)
def test_stage_on_local_cluster_writes_the_bytes_of_one_job(name, cluster, client, one_job):
    workdir, expected = one_job
    with distributed.get_task_stream(client) as tasks:
        result = execute_stage(name, workdir, values=rh.VALUES[name], force=True, runner=dask_runner(cluster))
    assert not result.skipped
    assert tasks.data, "nothing ran on the cluster's workers"
    assert rh.output_digests(result.output) == expected[name]
    assert plan_stage(name, workdir, rh.VALUES[name]).up_to_date


def test_materialised_jitter_on_local_cluster_equals_one_job(cluster, one_job, tmp_path):
    """The patches path (worker-side warps and chunks) too."""
    workdir, _ = one_job
    values = {**rh.VALUES["jitter"], "materialize": True}
    stage_out = rh.stage_output("jitter", workdir, values)
    keep = rh.move_aside(stage_out, tmp_path)  # the lazy jitter.h5 of the module's chain
    try:
        one = rh.output_digests(execute_stage("jitter", workdir, values=values, runner=rh.quiet_runner()).output)
        on_dask = execute_stage("jitter", workdir, values=values, force=True, runner=dask_runner(cluster))
        assert rh.output_digests(on_dask.output) == one
    finally:
        rh.remove(stage_out)
        keep.rename(stage_out)


def test_cli_backend_dask_with_scheduler_address(cluster, one_job, tmp_path):
    """``posepipe crop --backend dask --scheduler ADDRESS``: the documented command line."""
    workdir, expected = one_job
    args = rh.cli_args("crop", rh.VALUES["crop"]) + ["--force", "--backend", "dask", "--scheduler",
                                                     cluster.scheduler_address]
    done = rh.posepipe(args, workdir, tmp_path)
    assert done.returncode == 0, done.output
    assert rh.output_digests(workdir / "crops.h5") == expected["crop"]


def test_unreachable_scheduler_is_one_line_and_changes_nothing(one_job, tmp_path):
    workdir, expected = one_job
    args = rh.cli_args("crop", rh.VALUES["crop"]) + ["--force", "--backend", "dask", "--scheduler",
                                                     "tcp://127.0.0.1:9"]
    done = rh.posepipe(args, workdir, tmp_path, timeout=120)
    assert done.returncode == 2, done.output
    assert len(done.error_lines) == 1 and "cannot reach the dask scheduler" in done.error_lines[0], done.output
    assert "Traceback" not in done.output
    assert rh.output_digests(workdir / "crops.h5") == expected["crop"]
    assert not rh.temporaries(workdir / "crops.h5")
