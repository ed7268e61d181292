"""Data parallel: batch sharding, gradient averaging, and 2 gloo processes == 1 process."""

from __future__ import annotations

import csv
import multiprocessing
import os
import socket
import subprocess
import sys
import traceback
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.train import ShardedBatchSampler
from facefactor.train.distributed import cleanup, epoch_permutation, info, setup
from trainer_toy import make_trainer

HERE = Path(__file__).resolve().parent


def _losses(path: Path) -> list[float]:
    with open(path, newline="") as fh:
        return [float(r["train/loss"]) for r in csv.DictReader(fh)]


def test_epoch_permutation_is_a_function_of_seed_and_epoch() -> None:
    a = epoch_permutation(50, seed=3, epoch=2)
    assert np.array_equal(a, epoch_permutation(50, seed=3, epoch=2))
    assert sorted(a.tolist()) == list(range(50))
    assert not np.array_equal(a, epoch_permutation(50, seed=3, epoch=3))
    assert not np.array_equal(a, epoch_permutation(50, seed=4, epoch=2))
    assert np.array_equal(epoch_permutation(5, 0, 0, shuffle=False), np.arange(5))


@pytest.mark.parametrize("n,batch,world,drop_last", [(37, 8, 2, False), (37, 8, 3, False), (37, 8, 2, True),
                                                     (33, 8, 2, False), (16, 4, 4, False)])
def test_shards_partition_the_single_process_batches(n: int, batch: int, world: int, drop_last: bool) -> None:
    single = list(ShardedBatchSampler(n, batch, seed=5, drop_last=drop_last, rank=0, world_size=1))
    shards = [list(ShardedBatchSampler(n, batch, seed=5, drop_last=drop_last, rank=r, world_size=world))
              for r in range(world)]
    expected = [b for b in single if len(b) >= world]  # a last batch smaller than the world is dropped
    assert all(len(s) == len(expected) for s in shards)
    assert len(ShardedBatchSampler(n, batch, seed=5, drop_last=drop_last, rank=0, world_size=world)) == len(expected)
    for i, global_batch in enumerate(expected):
        joined = sum((shards[r][i] for r in range(world)), [])
        assert joined == global_batch  # contiguous shares, in order, no duplicates
        sizes = [len(shards[r][i]) for r in range(world)]
        assert max(sizes) - min(sizes) <= 1
    if drop_last:
        assert all(len(b) == batch for b in expected)


def test_sampler_rejects_bad_sizes() -> None:
    with pytest.raises(ValueError, match="smaller than the 4 processes"):
        ShardedBatchSampler(10, 2, rank=0, world_size=4)
    with pytest.raises(ValueError, match="positive batch_size"):
        ShardedBatchSampler(10, 0)


def test_setup_without_torchrun_is_single_process(monkeypatch) -> None:
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    dist = setup()
    assert (dist.rank, dist.world_size, dist.distributed) == (0, 1, False)
    assert info() == dist
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "5")
    with pytest.raises(ValueError, match="RANK='5' with WORLD_SIZE=2"):
        setup()
    monkeypatch.setenv("RANK", "1")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    with pytest.raises(ValueError, match="MASTER_ADDR is not set"):
        setup()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _single_process(run: Path) -> list[float]:
    make_trainer(run, epochs=3, batch_size=8, n=36).fit()
    return _losses(run / "steps.csv")


def _ddp_child(rank: int, world: int, port: int, run: str) -> None:
    """One process of the data-parallel run (forked from the test, so torch is already imported)."""
    code = 1
    try:
        os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                           "LOCAL_WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
        torch.set_num_threads(1)
        dist = setup(backend="gloo")
        assert (dist.rank, dist.world_size, dist.backend) == (rank, world, "gloo")
        try:
            make_trainer(Path(run), epochs=3, batch_size=8, n=36).fit()
        finally:
            cleanup()
        code = 0
    except BaseException:  # report, then leave without running the parent's (pytest's) exit handlers
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def test_two_gloo_processes_match_one_process(tmp_path: Path) -> None:
    """Global batch 8 as 2 x 4 on two CPU processes: the same loss trajectory as 1 x 8.

    The two processes get the environment torchrun would give them (RANK, WORLD_SIZE,
    LOCAL_RANK, MASTER_ADDR, MASTER_PORT) and join a gloo group on 127.0.0.1; they are forked
    from the test process to skip two torch start-ups. ``test_torchrun_launch`` (slow) runs
    torchrun itself.
    """
    single = _single_process(tmp_path / "single")  # first: the children inherit its imports
    run = tmp_path / "ddp"
    port = _free_port()
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_ddp_child, args=(rank, 2, port, str(run))) for rank in range(2)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=60)
    for proc in procs:
        if proc.is_alive():
            proc.kill()
            proc.join()
    assert [p.exitcode for p in procs] == [0, 0]
    ddp = _losses(run / "steps.csv")
    assert len(ddp) == len(single) == 3 * 5  # 36 samples: 4 batches of 8 and one of 4 (2 + 2)
    np.testing.assert_allclose(ddp, single, rtol=1e-5, atol=1e-6)
    with open(run / "log.csv", newline="") as fh:
        assert [r["epoch"] for r in csv.DictReader(fh)] == ["1", "2", "3"]  # rank 0 alone writes the logs


@pytest.mark.slow
def test_torchrun_launch(tmp_path: Path) -> None:
    run = tmp_path / "torchrun"
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           str(HERE / "trainer_worker.py"), "ddp", str(run)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    np.testing.assert_allclose(_losses(run / "steps.csv"), _single_process(tmp_path / "single"),
                               rtol=1e-5, atol=1e-6)
