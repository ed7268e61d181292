"""Evaluations after every training epoch, for learning curves.

A caller that wants, say, the reconstruction error in mm of training and held-out faces after
every epoch of any method registers a function for the duration of the training::

    with epoch_evaluation(lambda model: {"test_e_avd": error(model, test_faces)}):
        train_run("coma", store, run)

Every :class:`facefactor.train.Trainer` epoch then adds ``eval/test_e_avd`` to its ``log.csv`` row
(main process only). The function gets the model being trained, in eval mode and under
``torch.no_grad()``; the torch random state is restored afterwards, so an evaluation that draws
random numbers does not change the training.
"""

from __future__ import annotations

import contextlib
import math
from typing import Callable, Iterator, Mapping

import torch
from torch import nn

__all__ = ["epoch_evaluation", "run_epoch_evaluations"]

EpochEval = Callable[[nn.Module], Mapping[str, float]]
_HOOKS: list[EpochEval] = []


@contextlib.contextmanager
def epoch_evaluation(fn: EpochEval) -> Iterator[None]:
    """Run ``fn(model) -> {name: value}`` after every epoch of every Trainer inside the block."""
    if not callable(fn):
        raise TypeError(f"epoch_evaluation: expected a callable, got {type(fn).__name__}")
    _HOOKS.append(fn)
    try:
        yield
    finally:
        _HOOKS.remove(fn)


def run_epoch_evaluations(model: nn.Module) -> dict[str, float]:
    """The ``eval/<name>`` values of every registered evaluation on ``model`` (``{}`` if none)."""
    if not _HOOKS:
        return {}
    out: dict[str, float] = {}
    was_training = model.training
    cpu_state = torch.get_rng_state()
    cuda_state = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    model.eval()
    try:
        with torch.no_grad():
            for fn in list(_HOOKS):
                for key, value in fn(model).items():
                    value = float(value)
                    out[f"eval/{key}"] = value if math.isfinite(value) else math.nan
    finally:
        model.train(was_training)
        torch.set_rng_state(cpu_state)
        if cuda_state is not None:
            torch.cuda.set_rng_state_all(cuda_state)
    return out
