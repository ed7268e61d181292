"""A toy regression problem for the trainer tests, shared with the subprocess worker.

Not a test module: ``test_*`` files import it, and ``trainer_worker.py`` runs it in subprocesses
(torchrun for the data-parallel test, a process killed mid-epoch for the resume test).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from facefactor.train import TrainConfig, Trainer

DIM = 6


class DictDataset(torch.utils.data.Dataset):
    """``n`` samples ``{"x": (DIM,), "y": (1,), "index": i}`` of a fixed nonlinear function."""

    def __init__(self, n: int, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, DIM, generator=g)
        w = torch.randn(DIM, 1, generator=g)
        self.y = torch.tanh(self.x @ w) + 0.1 * self.x[:, :1] ** 2

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {"x": self.x[i], "y": self.y[i], "index": i}


def make_model(dropout: float = 0.0, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(DIM, 16), nn.Tanh(), nn.Dropout(dropout), nn.Linear(16, 1))


def mse_loss(model: nn.Module, batch: dict[str, Any], info: Any):
    pred = model(batch["x"])
    loss = (pred - batch["y"]).square().mean()
    return loss, {"mae": (pred - batch["y"]).abs().mean()}


def make_trainer(run_dir: Path, *, n: int = 40, epochs: int = 4, batch_size: int = 8, dropout: float = 0.0,
                 hang_at: tuple[int, int] | None = None, **cfg: Any) -> Trainer:
    """Adam + exponential LR decay on the toy data. ``hang_at=(epoch, batch)`` makes the loss
    write ``run_dir/hang`` and sleep there (the resume test kills the process then)."""
    model = make_model(dropout)
    opt = torch.optim.Adam(model.parameters(), lr=3e-2)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.9)

    def loss_fn(m, batch, info):
        if hang_at is not None and (info.epoch, info.batch_index) == tuple(hang_at):
            (Path(run_dir) / "hang").write_text(f"{os.getpid()}\n")
            time.sleep(120)
        return mse_loss(m, batch, info)

    config = TrainConfig(epochs=epochs, batch_size=batch_size, seed=cfg.pop("seed", 7), progress=False,
                         log_every=1, tensorboard=False, device="cpu", **cfg)  # cpu: the tests fork
    return Trainer(model, DictDataset(n), config, run_dir, loss_fn=loss_fn, optimizers=opt, schedulers=sched)


def _child(target: Callable[..., Any], args: tuple) -> None:
    code = 1
    try:
        target(*args)
        code = 0
    except BaseException:  # report, then leave without running the parent's (pytest's) exit handlers
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def kill_when(target: Callable[..., Any], args: tuple, ready: Callable[[], bool], timeout: float = 60.0) -> int:
    """Run ``target(*args)`` in a forked process, SIGKILL it as soon as ``ready()``; its exit code.

    Forked, so the child starts with torch already imported (no interpreter start-up).

    Raises:
        AssertionError: if the child ends or ``timeout`` passes before ``ready()``.
    """
    proc = multiprocessing.get_context("fork").Process(target=_child, args=(target, args))
    proc.start()
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            if not proc.is_alive() or time.monotonic() > deadline:
                raise AssertionError(f"the child ended (exit code {proc.exitcode}) or timed out before it was killed")
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.is_alive():
            proc.join(timeout=30)
        if proc.is_alive():
            proc.kill()
            proc.join()
    return int(proc.exitcode)
