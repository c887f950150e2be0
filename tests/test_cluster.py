"""Jobs on a Dask cluster (``--scheduler ADDRESS``, lio/cluster.py) give the local pool's results, job for job."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lio.cluster import DaskPool, current_scheduler, scheduler
from lio.errors import LioError

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster():
    # two worker processes of one thread, as `dask worker ADDRESS --nthreads 1` on two machines would be
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c.scheduler_address


def _square(x: int) -> int:
    return x * x


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise LioError("three", field="x")
    return x


def test_scheduler_blocks_nest_and_check_the_address():
    assert current_scheduler() is None
    with scheduler("tcp://a:1"):
        with scheduler("tcp://b:2"):
            assert current_scheduler() == "tcp://b:2"
        assert current_scheduler() == "tcp://a:1"
    with scheduler(None):
        assert current_scheduler() is None
    with pytest.raises(LioError, match="host:port"), scheduler("nowhere"):
        pass


def test_pool_maps_and_raises_the_first_error(cluster):
    with DaskPool(cluster) as pool:
        assert sorted(pool.map(_square, list(range(6)))) == [0, 1, 4, 9, 16, 25]
        with pytest.raises(LioError, match="three"):
            list(pool.map(_fail_on_three, list(range(6))))


def test_an_unreachable_scheduler_is_one_error():
    with pytest.raises(LioError, match="cannot reach the Dask scheduler"), DaskPool("tcp://127.0.0.1:9", 1.0):
        pass


def test_evaluate_on_the_cluster_equals_the_local_pool(cluster, tmp_path):
    from lio.data.simulator import simulate_dataset
    from lio.evaluation import evaluate

    data = simulate_dataset(tmp_path / "sim", 10, 20.0, seed=4, progress=False)
    kw = {"split": "train", "methods": ["ekf", "motionless"], "oracle_sigma_m_s": 0.1, "progress": False}
    evaluate(data, tmp_path / "local", workers=1, **kw)
    with scheduler(cluster):
        evaluate(data, tmp_path / "dask", workers=1, **kw)
    local = json.loads((tmp_path / "local" / "summary.json").read_text())
    dask = json.loads((tmp_path / "dask" / "summary.json").read_text())
    assert local["sequences"] == dask["sequences"] >= 6
    for m in kw["methods"]:
        assert local["methods"][m] == dask["methods"][m], m
    by_name = {s["sequence"]: s for s in dask["per_sequence"]}
    for s in local["per_sequence"]:
        for m in kw["methods"]:
            assert s["methods"][m]["ate_m"] == by_name[s["sequence"]]["methods"][m]["ate_m"]


def test_crossval_folds_train_on_the_cluster_as_they_do_here(cluster, tmp_path):
    import torch

    from lio.crossval import train_folds
    from lio.data.simulator import simulate_dataset

    data = simulate_dataset(tmp_path / "sim", 8, 15.0, seed=5, progress=False)
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        "model: {name: ionext, options: {widths: [8, 16, 32, 64], depths: [1, 1, 1, 1]}}\n"
        "data: {num_workers: 0, stride_samples: 40}\n"
        "optim: {batch_size: 32, max_epochs: 1}\ntrainer: {accelerator: cpu, devices: 1, threads: 1}\n"
    )
    here = train_folds(data, cfg, tmp_path / "here", k=2, progress=False, log=lambda *_: None)
    with scheduler(cluster):
        there = train_folds(data, cfg, tmp_path / "there", k=2, progress=False, log=lambda *_: None)
    for a, b in zip(here.folds, there.folds, strict=True):
        assert (a.held_out, a.val, a.train, a.epochs) == (b.held_out, b.val, b.train, b.epochs)
        wa = torch.load(a.checkpoint, map_location="cpu", weights_only=True)["state_dict"]
        wb = torch.load(b.checkpoint, map_location="cpu", weights_only=True)["state_dict"]
        for k in wa:  # seeded and single-threaded: the same weights in another process
            np.testing.assert_allclose(wa[k].numpy(), wb[k].numpy(), rtol=1e-5, atol=1e-6, err_msg=k)
    assert json.loads((tmp_path / "there" / "crossval.json").read_text())["k"] == 2
