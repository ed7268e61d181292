"""The one training loop of every neural facefactor method.

A method plugs in with a model, one or more optimizers and a loss::

    def loss_fn(model, batch, info):                      # info: StepInfo
        recon = model.reconstruct(batch["vertices"])
        loss = (recon - batch["vertices"]).abs().mean()    # mean over the batch's samples
        return loss, {"l1": loss}

    model = MyModel(...)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    trainer = Trainer(model, train_data, TrainConfig(epochs=50, batch_size=16), run_dir,
                      loss_fn=loss_fn, optimizers=opt,
                      schedulers=torch.optim.lr_scheduler.ExponentialLR(opt, 0.99), val_data=val)
    result = trainer.fit()                                  # model is trained in place

Several optimizers (GANs) take a custom ``step(ctx, batch) -> logs`` that calls
``ctx.optimize(name, loss)`` for each::

    Trainer(model, data, cfg, run_dir, optimizers={"disc": opt_d, "gen": opt_g}, step=gan_step)

Schedules of several stages (pre-training, phases) are :func:`facefactor.train.run_stages`.

What the run directory gets: ``log.csv`` (a row per epoch: mean train logs ``train/*``,
validation ``val/*``, learning rates ``lr/*``, throughput, and ``eval/*`` of any
``facefactor.train.epoch_evaluation`` active around the training), ``steps.csv`` (a row every
``log_every`` steps), ``checkpoints/last.{safetensors,json}`` written atomically after every epoch
(and ``best.*`` when the best metric improves), ``tensorboard/`` if tensorboard is installed.
``resume=True`` restarts from ``last`` (model, optimizers, schedulers, RNG states, logs), so a
killed run loses at most the epoch it was in; the data order is a function of ``(seed,
epoch)`` alone, so the resumed run computes what the uninterrupted one would have.

Data parallel: run under torchrun; see :mod:`facefactor.train.distributed`. ``batch_size`` is
the global batch; logged losses are global-batch means.
"""

from __future__ import annotations

import dataclasses
import math
import random
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from facefactor._atomic import atomic_path
from facefactor.train import distributed as dist_utils
from facefactor.train.checkpoint import (
    checkpoint_exists,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from facefactor.train.epoch_eval import run_epoch_evaluations
from facefactor.train.logging import CsvLog, Progress, TensorBoardLog, format_duration

__all__ = [
    "TrainConfig",
    "OptimizerConfig",
    "make_optimizer",
    "make_scheduler",
    "StepInfo",
    "StepContext",
    "TrainStep",
    "LossFn",
    "TrainResult",
    "Trainer",
    "seed_everything",
]

Batch = Any
#: Config keys a resumed run may change without a warning.
_RESUME_FREE = frozenset({"epochs", "resume", "progress", "tensorboard", "log_every", "num_workers", "device",
                          "val_start"})  # val_start only acts on a fresh start
#: ``loss_fn(model, batch, info) -> (loss, logs)``: ``loss`` a scalar tensor, the mean over the
#: batch's samples; ``logs`` a dict of scalars (floats or 0-d tensors) to log.
LossFn = Callable[[nn.Module, Batch, "StepInfo"], "tuple[Tensor, Mapping[str, Any]]"]


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# -- configs ---------------------------------------------------------------------------------
@dataclass
class TrainConfig:
    """Settings of the loop shared by every neural method (each method's config embeds one).

    Attributes:
        epochs: passes over the training data.
        batch_size: global batch (split over processes under torchrun).
        seed: seeds the generators at the start and the data order of each epoch.
        shuffle: shuffle the training data each epoch.
        drop_last: drop a smaller last batch.
        val_every: validate every this many epochs (and after the last); 0: never.
        grad_clip: clip each optimizer's gradient norm to this; 0: no clipping.
        num_workers: DataLoader worker processes.
        deterministic: ``torch.use_deterministic_algorithms`` during the run (warn only).
        progress: progress bar on stderr (rank 0).
        log_every: write a ``steps.csv`` row every this many steps; 0: none.
        tensorboard: also log to TensorBoard when the package is installed.
        resume: continue from ``RUN/checkpoints/last`` if it exists.
        device: ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        keep_best: keep ``checkpoints/best`` for the best value of the trainer's best metric.
        val_start: with validation data, also validate the model before the first epoch ("epoch
            0"), so that the starting model is a candidate for ``checkpoints/best`` (a model that
            starts as a closed-form fit, e.g. ``residual="linear"``, is then never returned worse
            than it started on the validation data). The random generators are restored after
            it, so the training itself is unchanged; ignored on resume.
        patience: early stopping: end the run once the best metric has not improved for this
            many epochs after its best epoch (counted in epochs, so with ``val_every`` > 1 a
            run gets ``patience`` epochs, not validations); 0: always run every epoch. The
            schedule is the one of ``epochs`` (a cosine schedule is cut, not compressed);
            ``checkpoints/best`` keeps the best epoch as always.
    """

    epochs: int = 10
    batch_size: int = 16
    seed: int = 0
    shuffle: bool = True
    drop_last: bool = False
    val_every: int = 1
    grad_clip: float = 0.0
    num_workers: int = 0
    deterministic: bool = True
    progress: bool = True
    log_every: int = 10
    tensorboard: bool = True
    resume: bool = False
    device: str = "auto"
    keep_best: bool = True
    val_start: bool = False
    patience: int = 0

    def validate(self) -> None:
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"config {name}: expected >= 1, got {getattr(self, name)}")
        for name in ("val_every", "num_workers", "log_every", "patience"):
            if getattr(self, name) < 0:
                raise ValueError(f"config {name}: expected >= 0, got {getattr(self, name)}")
        if self.grad_clip < 0:
            raise ValueError(f"config grad_clip: expected >= 0, got {self.grad_clip}")


@dataclass
class OptimizerConfig:
    """An optimizer and its learning-rate schedule, stepped once per epoch.

    Attributes:
        name: ``"adam"``, ``"adamw"`` or ``"sgd"``.
        lr: initial learning rate.
        weight_decay: L2 penalty (decoupled for adamw).
        momentum: SGD momentum.
        betas: Adam betas.
        schedule: ``"constant"``, ``"exponential"`` (lr * gamma^epoch), ``"step"`` (times gamma
            every ``step_size`` epochs) or ``"cosine"`` (to ``min_lr`` over the run).
        gamma: decay factor of the exponential and step schedules.
        step_size: epochs between decays of the step schedule.
        min_lr: final learning rate of the cosine schedule.
    """

    name: str = "adam"
    lr: float = 1e-3
    weight_decay: float = 0.0
    momentum: float = 0.9
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    schedule: str = "constant"
    gamma: float = 1.0
    step_size: int = 1
    min_lr: float = 0.0

    def validate(self) -> None:
        if self.name not in ("adam", "adamw", "sgd"):
            raise ValueError(f"config optimizer.name: expected adam, adamw or sgd, got {self.name!r}")
        if self.schedule not in ("constant", "exponential", "step", "cosine"):
            raise ValueError(f"config optimizer.schedule: expected constant, exponential, step or cosine, "
                             f"got {self.schedule!r}")
        if not self.lr > 0:
            raise ValueError(f"config optimizer.lr: expected > 0, got {self.lr}")
        if len(self.betas) != 2:
            raise ValueError(f"config optimizer.betas: expected two values, got {self.betas}")
        if self.step_size < 1:
            raise ValueError(f"config optimizer.step_size: expected >= 1, got {self.step_size}")


def make_optimizer(params: Any, config: OptimizerConfig) -> torch.optim.Optimizer:
    """The optimizer ``config`` names, over ``params``."""
    config.validate()
    if config.name == "sgd":
        return torch.optim.SGD(params, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay)
    cls = torch.optim.Adam if config.name == "adam" else torch.optim.AdamW
    return cls(params, lr=config.lr, betas=tuple(config.betas), weight_decay=config.weight_decay)


def make_scheduler(optimizer: torch.optim.Optimizer, config: OptimizerConfig, epochs: int) -> Any:
    """The per-epoch learning-rate schedule ``config`` names (None for ``"constant"``)."""
    config.validate()
    sched = torch.optim.lr_scheduler
    if config.schedule == "exponential":
        return sched.ExponentialLR(optimizer, gamma=config.gamma)
    if config.schedule == "step":
        return sched.StepLR(optimizer, step_size=config.step_size, gamma=config.gamma)
    if config.schedule == "cosine":
        return sched.CosineAnnealingLR(optimizer, T_max=max(epochs, 1), eta_min=config.min_lr)
    return None


# -- one step --------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepInfo:
    """Where a step is in the run (given to losses, e.g. for annealing).

    Attributes:
        epoch: 0-based epoch.
        epochs: total epochs.
        batch_index: 0-based batch within the epoch.
        num_batches: batches per epoch.
        step: 0-based global step (batches done before this one, over all epochs).
        batch_size: samples of this batch in this process.
        global_batch_size: samples of this batch over all processes.
        rank: this process.
        world_size: number of processes.
        training: False during validation.
    """

    epoch: int
    epochs: int
    batch_index: int
    num_batches: int
    step: int
    batch_size: int
    global_batch_size: int
    rank: int = 0
    world_size: int = 1
    training: bool = True

    @property
    def progress(self) -> float:
        """Fractional epochs done, ``epoch + batch_index / num_batches``."""
        return self.epoch + self.batch_index / max(self.num_batches, 1)


class StepContext:
    """What a training step works with: the model, the optimizers and :meth:`optimize`."""

    def __init__(self, model: nn.Module, optimizers: dict[str, torch.optim.Optimizer], info: StepInfo,
                 grad_clip: float = 0.0):
        self.model = model
        self.optimizers = optimizers
        self.info = info
        self.grad_clip = grad_clip

    def optimize(self, name: str, loss: Tensor) -> float | None:
        """One update of optimizer ``name`` by ``loss``: zero its gradients, backward, average the
        gradients over processes (sample-weighted), clip, step.

        Args:
            name: key of the optimizer.
            loss: scalar tensor, the mean over this process's samples.

        Returns:
            The gradient norm before clipping when clipping is on, else None.

        Raises:
            KeyError: for an unknown optimizer name.
            FloatingPointError: for a non-finite loss.
        """
        try:
            opt = self.optimizers[name]
        except KeyError:
            raise KeyError(f"no optimizer named {name!r}; have {sorted(self.optimizers)}") from None
        if loss.ndim != 0:
            raise ValueError(f"expected a scalar loss for optimizer {name!r}, got shape {tuple(loss.shape)}")
        if not torch.isfinite(loss.detach()):
            raise FloatingPointError(f"loss for optimizer {name!r} is {loss.item()} at epoch "
                                     f"{self.info.epoch + 1}, step {self.info.step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for group in opt.param_groups for p in group["params"]]
        if self.info.world_size > 1:
            dist_utils.all_reduce_gradients(params, self.info.batch_size / self.info.global_batch_size)
        norm = None
        if self.grad_clip > 0:
            norm = float(torch.nn.utils.clip_grad_norm_(params, self.grad_clip))
        opt.step()
        return norm


class TrainStep(Protocol):
    """``step(ctx, batch) -> logs``: update the model on one batch, return scalars to log."""

    def __call__(self, ctx: StepContext, batch: Batch) -> Mapping[str, Any]: ...


class _LossStep:
    """The step of a ``loss_fn``: its loss minimised by the "main" optimizer, its logs as given."""

    def __init__(self, loss_fn: LossFn):
        self.loss_fn = loss_fn

    def __call__(self, ctx: StepContext, batch: Batch) -> dict[str, Any]:
        loss, extra = self.loss_fn(ctx.model, batch, ctx.info)
        ctx.optimize("main", loss)
        return {"loss": loss.detach(), **extra}


@dataclass
class TrainResult:
    """What :meth:`Trainer.fit` returns.

    Attributes:
        epochs: epochs completed (over all sessions of a resumed run).
        steps: optimizer steps (batches) done.
        history: one dict per epoch, as the rows of ``log.csv``.
        best_metric: the metric that chose ``checkpoints/best``.
        best_value: its best value (None if never measured).
        best_epoch: the epoch (1-based) of the best value; 0 for the starting model (``val_start``).
        resumed_from: the epoch a resumed run started after, else None.
        wall_time_s: seconds this call took.
        start: the validation logs (``val/*``) of the starting model with ``val_start``, else None.
        stopped_early: ``patience`` ended the run before ``epochs``.
    """

    epochs: int
    steps: int
    history: list[dict[str, Any]]
    best_metric: str
    best_value: float | None
    best_epoch: int | None
    resumed_from: int | None
    wall_time_s: float
    start: dict[str, float] | None = None
    stopped_early: bool = False


def _scalar(value: Any, key: str) -> float:
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(f"log {key!r}: expected a scalar, got a tensor of shape {tuple(value.shape)}")
        return float(value.detach().item())
    if isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool):
        return float(value)
    raise TypeError(f"log {key!r}: expected a number or a scalar tensor, got {type(value).__name__}")


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch


def _resolve_device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("config device is 'cuda' but CUDA is not available")
        return torch.device(f"cuda:{local_rank}")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ValueError(f"config device: unknown device {name!r}") from None


class _Meter:
    """Sample-weighted means of logged scalars (each key over the steps that logged it)."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.weights: dict[str, float] = {}

    def add(self, values: Mapping[str, float], weight: float) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + v * weight
            self.weights[k] = self.weights.get(k, 0.0) + weight

    def means(self) -> dict[str, float]:
        return {k: self.sums[k] / self.weights[k] for k in sorted(self.sums) if self.weights[k] > 0}


def _global_mean(values: Mapping[str, float], n_local: int, n_global: int, world: int) -> dict[str, float]:
    """Sample-weighted mean over processes of per-process batch means."""
    if world <= 1 or not values:
        return dict(values)
    keys = sorted(values)
    vec = torch.tensor([values[k] * n_local for k in keys], dtype=torch.float64)
    dist_utils.all_reduce_sum(vec)
    return {k: float(v) / n_global for k, v in zip(keys, vec.tolist())}


# -- the trainer -----------------------------------------------------------------------------
class Trainer:
    """Train ``model`` on ``train_data``; see the module docstring for how a method plugs in.

    Args:
        model: the module (trained in place; its ``state_dict`` is checkpointed).
        train_data: a map-style dataset (``len`` and ``[i]``) of batches' items, e.g.
            ``Store.torch_dataset(indices)`` (dicts with ``"vertices"`` (V, 3) float32, ...).
        config: the loop settings.
        run_dir: the run directory (created if needed).
        loss_fn: ``loss_fn(model, batch, info) -> (loss, logs)``, minimised by the optimizer
            ``"main"``. Give exactly one of ``loss_fn`` and ``step``.
        step: a :class:`TrainStep` for several optimizers.
        optimizers: one optimizer (named ``"main"``) or a dict name -> optimizer.
        schedulers: None, one LR scheduler, or a dict name -> scheduler; stepped after every
            epoch (``ReduceLROnPlateau`` with the best metric's value).
        val_data: optional validation dataset, evaluated every ``config.val_every`` epochs.
        val_fn: ``val_fn(model, batch, info) -> logs`` (scalars, batch means) under no_grad;
            default the first phase's ``loss_fn``, logged as ``val/loss`` and ``val/<log>``.
        best_metric: the epoch log to minimise for ``checkpoints/best``; default ``"val/loss"``
            with validation data, else ``"train/loss"``.
        collate_fn: DataLoader collate function of the training batches (default torch's
            ``default_collate``); validation batches always use the default.
        on_epoch_end: optional ``fn(trainer, row)`` after each epoch's log row (every process).

    Raises:
        ValueError: for inconsistent arguments (both or neither of loss_fn and step, an empty
            dataset, ...).
    """

    def __init__(self, model: nn.Module, train_data: Any, config: TrainConfig, run_dir: str | Path, *,
                 loss_fn: LossFn | None = None, step: TrainStep | None = None,
                 optimizers: torch.optim.Optimizer | dict[str, torch.optim.Optimizer],
                 schedulers: Any = None, val_data: Any = None,
                 val_fn: Callable[[nn.Module, Batch, StepInfo], Mapping[str, Any]] | None = None,
                 best_metric: str | None = None, collate_fn: Callable | None = None,
                 on_epoch_end: Callable[["Trainer", dict[str, Any]], None] | None = None,
                 label: str = ""):
        if (loss_fn is None) == (step is None):
            raise ValueError("give the Trainer exactly one of loss_fn and step")
        config.validate()
        self.model = model
        self.train_data = train_data
        self.config = config
        self.run_dir = Path(run_dir)
        self.label = label  # named in the progress lines ("phase 2/4 exp: epoch 1/3")
        self.step_fn: TrainStep = _LossStep(loss_fn) if loss_fn is not None else step  # type: ignore[assignment]
        self.optimizers = {"main": optimizers} if isinstance(optimizers, torch.optim.Optimizer) else dict(optimizers)
        if not self.optimizers:
            raise ValueError("the Trainer needs at least one optimizer")
        if schedulers is None:
            self.schedulers: dict[str, Any] = {}
        elif isinstance(schedulers, Mapping):
            self.schedulers = dict(schedulers)
        else:
            self.schedulers = {"main": schedulers}
        self.val_data = val_data
        self.val_fn = val_fn
        if val_fn is None and val_data is not None:
            if not isinstance(self.step_fn, _LossStep):
                raise ValueError("a custom step needs a val_fn to validate")
            loss_of = self.step_fn.loss_fn

            def default_val(model: nn.Module, batch: Batch, info: StepInfo) -> dict[str, Any]:
                loss, logs = loss_of(model, batch, info)
                return {"loss": loss, **logs}

            self.val_fn = default_val
        self.best_metric = best_metric or ("val/loss" if val_data is not None else "train/loss")
        self.collate_fn = collate_fn
        self.on_epoch_end = on_epoch_end
        if len(train_data) == 0:
            raise ValueError("the training dataset is empty")
        self.dist = dist_utils.info()
        self.device = _resolve_device(config.device, self.dist.local_rank)
        self.checkpoint_dir = self.run_dir / "checkpoints"
        self.history: list[dict[str, Any]] = []
        self.step = 0
        self.epoch = 0
        self.best_value: float | None = None
        self.best_epoch: int | None = None
        self.start: dict[str, float] | None = None
        self._epoch_seconds: list[float] = []

    # -- data ----------------------------------------------------------------------------------
    def _loader(self, dataset: Any, sampler: dist_utils.ShardedBatchSampler,
                collate_fn: Callable | None = None) -> torch.utils.data.DataLoader:
        kwargs: dict[str, Any] = {}
        if self.config.num_workers > 0:
            seed = self.config.seed

            def init_worker(worker_id: int) -> None:
                seed_everything(seed * 1009 + sampler.epoch * 31 + worker_id)

            kwargs.update(worker_init_fn=init_worker)
        return torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=self.config.num_workers,
                                           collate_fn=collate_fn, pin_memory=self.device.type == "cuda",
                                           **kwargs)

    # -- checkpoints ---------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        return {
            "epoch": self.epoch,
            "step": self.step,
            "optimizers": {k: v.state_dict() for k, v in self.optimizers.items()},
            "schedulers": {k: v.state_dict() for k, v in self.schedulers.items()},
            "rng": rng_state(),
            "best": {"metric": self.best_metric, "value": self.best_value, "epoch": self.best_epoch},
            "history": self.history,
            "start": self.start,
            "world_size": self.dist.world_size,
            "config": dataclasses.asdict(self.config),
        }

    def _save(self, improved: bool) -> None:
        last = self.checkpoint_dir / "last"
        save_checkpoint(last, self.model, self._state())
        if improved and self.config.keep_best:
            for suffix in (".safetensors", ".json"):
                with atomic_path(self.checkpoint_dir / f"best{suffix}") as tmp:
                    shutil.copyfile(last.with_name("last" + suffix), tmp)

    def _restore(self) -> None:
        where = self.checkpoint_dir / "last.json"
        ckpt = load_checkpoint(self.checkpoint_dir / "last", map_location="cpu")
        state = _check_resume_state(ckpt.state, where, self.optimizers, self.schedulers)
        try:
            missing, unexpected = self.model.load_state_dict(ckpt.model_state, strict=False)
        except RuntimeError as err:
            raise ValueError(f"{self.checkpoint_dir}/last.safetensors: does not match the model: "
                             f"{' '.join(str(err).split())[:300]}") from None
        if missing or unexpected:
            raise ValueError(f"{self.checkpoint_dir}/last: does not match the model: missing "
                             f"{sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
        for field, loads in ([(f"optimizers.{n}", (o.load_state_dict, state["optimizers"][n]))
                              for n, o in self.optimizers.items()]
                             + [(f"schedulers.{n}", (sc.load_state_dict, state["schedulers"][n]))
                                for n, sc in self.schedulers.items()]
                             + [("rng", (set_rng_state, state["rng"]))]):
            fn, value = loads
            try:
                fn(value)
            except (ValueError, TypeError, KeyError, IndexError, RuntimeError, OverflowError) as err:
                text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
                raise ValueError(f"{where}: state.{field}: cannot be restored "
                                 f"({type(err).__name__}: {' '.join(text.split())[:200]})") from None
        saved, now = state["config"], dataclasses.asdict(self.config)
        changed = sorted(k for k in set(saved) | set(now)
                         if k not in _RESUME_FREE and saved.get(k) != now.get(k))
        if changed:
            warnings.warn(f"resuming {self.checkpoint_dir}/last with a different config: "
                          + ", ".join(f"{k} {saved.get(k)!r} -> {now.get(k)!r}" for k in changed), stacklevel=3)
        if int(state.get("world_size", 1)) != self.dist.world_size:
            warnings.warn(f"resuming a run of {state.get('world_size')} processes on {self.dist.world_size}: "
                          f"the same global batches, but not bit-identical arithmetic", stacklevel=3)
        self.epoch, self.step = state["epoch"], state["step"]
        self.history = list(state["history"])
        best = state["best"]
        self.best_value, self.best_epoch = best["value"], best["epoch"]
        start = state.get("start")
        self.start = {str(k): float(v) for k, v in start.items()} if isinstance(start, dict) else None

    def _validate_start(self) -> None:
        """``val_start``: validate the starting model as epoch 0, a candidate for ``best``."""
        saved = rng_state()  # the loaders draw seeds: keep the training's random stream as it was
        self.start = {f"val/{k}": v for k, v in self.validate().items()}
        set_rng_state(saved)
        value = self.start.get(self.best_metric)
        if value is not None and math.isfinite(value):
            self.best_value, self.best_epoch = float(value), 0
            if self.dist.is_main and self.config.keep_best:
                save_checkpoint(self.checkpoint_dir / "best", self.model, self._state())

    # -- the loop ------------------------------------------------------------------------------
    def fit(self) -> TrainResult:
        """Train for ``config.epochs`` (resuming if asked) and return the run's summary.

        Raises:
            FileExistsError: if the run directory holds a checkpoint and ``resume`` is off.
            FloatingPointError: for a non-finite loss.
        """
        cfg = self.config
        start_time = time.perf_counter()
        previous_det = torch.are_deterministic_algorithms_enabled()
        previous_warn = torch.is_deterministic_algorithms_warn_only_enabled()
        if cfg.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        try:
            return self._fit(start_time)
        finally:
            torch.use_deterministic_algorithms(previous_det, warn_only=previous_warn)

    def _fit(self, start_time: float) -> TrainResult:
        cfg, main = self.config, self.dist.is_main
        self.model.to(self.device)
        resumed_from = None
        _check_complete(self.checkpoint_dir / "last")
        if checkpoint_exists(self.checkpoint_dir / "last"):
            if not cfg.resume:
                raise FileExistsError(f"{self.checkpoint_dir}/last already exists: continue that run with "
                                      f"resume=true, or train into a new directory")
            self._restore()
            resumed_from = self.epoch
        else:
            seed_everything(cfg.seed + 1_000_003 * self.dist.rank)
        self.model.to(self.device)
        dist_utils.broadcast_module(self.model)
        if resumed_from is None and cfg.val_start and self.val_data is not None:
            self._validate_start()

        epochs_log = CsvLog(self.run_dir / "log.csv", leading=("epoch", "step")) if main else None
        steps_log = CsvLog(self.run_dir / "steps.csv", leading=("epoch", "step")) if main and cfg.log_every else None
        if resumed_from is not None:
            # the checkpoint's history is the epoch log of the epochs it holds; steps of later
            # (lost) epochs go
            if epochs_log is not None:
                epochs_log.rewrite(self.history)
            if steps_log is not None:
                steps_log.truncate(lambda row: row.get("epoch", "") != "" and int(row["epoch"]) <= resumed_from)
        board = TensorBoardLog(self.run_dir / "tensorboard", enabled=main and cfg.tensorboard)

        sampler = dist_utils.ShardedBatchSampler(len(self.train_data), cfg.batch_size, cfg.seed, cfg.shuffle,
                                                 cfg.drop_last, self.dist.rank, self.dist.world_size)
        if len(sampler) == 0:
            raise ValueError(f"no training batch: {len(self.train_data)} samples, batch_size {cfg.batch_size}, "
                             f"drop_last {cfg.drop_last}")
        loader = self._loader(self.train_data, sampler, self.collate_fn)
        try:
            while self.epoch < cfg.epochs and not self.patience_spent():
                row, improved = self._train_epoch(sampler, loader, steps_log)
                if epochs_log is not None:
                    epochs_log.append(row)
                board.scalars({k: v for k, v in row.items() if k not in ("epoch", "step")}, self.step)
                if self.dist.is_main:  # after the logs: a run killed in between redoes this epoch
                    self._save(improved)
                dist_utils.barrier()
                if self.on_epoch_end is not None:
                    self.on_epoch_end(self, row)
        finally:
            board.close()
        return TrainResult(epochs=self.epoch, steps=self.step, history=list(self.history),
                           best_metric=self.best_metric, best_value=self.best_value, best_epoch=self.best_epoch,
                           resumed_from=resumed_from, wall_time_s=time.perf_counter() - start_time,
                           start=self.start, stopped_early=self.epoch < cfg.epochs)

    def patience_spent(self) -> bool:
        """Whether ``patience`` ends the run now: the best metric is measured on validation data
        and has not improved for ``patience`` epochs after its best epoch (0 for the starting model)."""
        cfg = self.config
        if not cfg.patience or self.best_epoch is None or not self.best_metric.startswith("val/"):
            return False
        return self.epoch - self.best_epoch >= cfg.patience

    def _train_epoch(self, sampler: dist_utils.ShardedBatchSampler, loader: Any,
                     steps_log: CsvLog | None) -> tuple[dict[str, Any], bool]:
        """One epoch: train, validate, step the schedulers. Returns its log row and whether the
        best metric improved."""
        cfg, epoch = self.config, self.epoch
        sampler.set_epoch(epoch)
        sizes = sampler.global_sizes(epoch)
        prefix = f"{self.label}: " if self.label else ""
        # a tqdm bar on a terminal; in a log, a line at every tenth of the epoch (facefactor.progress)
        progress = Progress(len(sizes), desc=f"{prefix}epoch {epoch + 1}/{cfg.epochs}", unit="batches",
                            enabled=cfg.progress and self.dist.is_main, lines=10)
        meter = _Meter()
        t0 = time.perf_counter()
        self.model.train()
        for index, batch in enumerate(loader):
            batch = _to_device(batch, self.device)
            n_local = len(sampler.shard(np.arange(sizes[index])))
            info = StepInfo(epoch=epoch, epochs=cfg.epochs, batch_index=index, num_batches=len(sizes),
                            step=self.step, batch_size=n_local, global_batch_size=sizes[index],
                            rank=self.dist.rank, world_size=self.dist.world_size)
            ctx = StepContext(self.model, self.optimizers, info, cfg.grad_clip)
            logs = {k: _scalar(v, k) for k, v in self.step_fn(ctx, batch).items()}
            logs = _global_mean(logs, n_local, sizes[index], self.dist.world_size)
            meter.add(logs, sizes[index])
            self.step += 1
            if steps_log is not None and (self.step % cfg.log_every == 0 or index == len(sizes) - 1):
                steps_log.append({"epoch": epoch + 1, "step": self.step, **{f"train/{k}": v for k, v in logs.items()}})
            progress.update(1, "  ".join(f"{k} {v:.4g}" for k, v in logs.items() if k.endswith("loss")))
        seconds = time.perf_counter() - t0
        row: dict[str, Any] = {"epoch": epoch + 1, "step": self.step}
        row.update({f"train/{k}": v for k, v in meter.means().items()})
        row.update({f"lr/{name}": opt.param_groups[0]["lr"] for name, opt in self.optimizers.items()})
        row["time/epoch_s"] = seconds
        row["time/samples_per_s"] = sum(sizes) / seconds if seconds > 0 else math.nan
        if self.val_data is not None and cfg.val_every and ((epoch + 1) % cfg.val_every == 0
                                                            or epoch + 1 == cfg.epochs):
            row.update({f"val/{k}": v for k, v in self.validate().items()})
        if self.dist.is_main:
            row.update(run_epoch_evaluations(self.model))
        for sched in self.schedulers.values():
            if isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau):
                if self.best_metric in row:
                    sched.step(row[self.best_metric])
            else:
                sched.step()
        improved = False
        value = row.get(self.best_metric)
        if value is not None and math.isfinite(value) and (self.best_value is None or value < self.best_value):
            self.best_value, self.best_epoch, improved = float(value), epoch + 1, True
        self.epoch = epoch + 1
        self.history.append(row)
        summary = "  ".join(f"{k} {v:.4g}" for k, v in row.items() if k.endswith("loss"))
        self._epoch_seconds.append(time.perf_counter() - t0)
        left = (cfg.epochs - self.epoch) * sum(self._epoch_seconds) / len(self._epoch_seconds)
        progress.close(f"{summary}  {row['time/samples_per_s']:.1f} samples/s  run ETA {format_duration(left)}")
        return row, improved

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Sample-weighted means of ``val_fn`` over the validation data (all processes)."""
        if self.val_data is None or self.val_fn is None:
            return {}
        cfg = self.config
        sampler = dist_utils.ShardedBatchSampler(len(self.val_data), cfg.batch_size, shuffle=False,
                                                 rank=self.dist.rank, world_size=self.dist.world_size)
        sizes = sampler.global_sizes(0)
        meter = _Meter()
        was_training = self.model.training
        self.model.eval()
        # torch's default collate: a training collate_fn (an augmentation such as part swapping)
        # must not change the faces early stopping is measured on
        for index, batch in enumerate(self._loader(self.val_data, sampler)):
            batch = _to_device(batch, self.device)
            n_local = len(sampler.shard(np.arange(sizes[index])))
            info = StepInfo(epoch=self.epoch, epochs=cfg.epochs, batch_index=index, num_batches=len(sizes),
                            step=self.step, batch_size=n_local, global_batch_size=sizes[index],
                            rank=self.dist.rank, world_size=self.dist.world_size, training=False)
            logs = {k: _scalar(v, k) for k, v in self.val_fn(self.model, batch, info).items()}
            meter.add(_global_mean(logs, n_local, sizes[index], self.dist.world_size), sizes[index])
        self.model.train(was_training)
        return meter.means()


def _check_complete(stem: Path) -> None:
    """Refuse a checkpoint of which one file is missing: resuming from it, or starting afresh over
    it, would silently mix two runs."""
    halves = [stem.with_name(stem.name + suffix) for suffix in (".safetensors", ".json")]
    present = [p for p in halves if p.is_file()]
    if len(present) == 1:
        lost = next(p for p in halves if p not in present)
        raise ValueError(f"{stem}: incomplete checkpoint: {lost.name} is missing ({present[0].name} is there); "
                         f"the run cannot resume from it. Restore {lost.name}, or delete {present[0]} and the "
                         f"run's log.csv to train that run again from epoch 1")


def _check_resume_state(state: Any, where: Path, optimizers: dict[str, Any], schedulers: dict[str, Any]
                        ) -> dict[str, Any]:
    """The training state of a checkpoint, checked against its schema (types and ranges) before any
    of it is used; every message names the file and the field."""
    if not isinstance(state, dict):
        raise ValueError(f"{where}: state: expected an object")

    def need(key: str, kind: Any, what: str) -> Any:
        if key not in state:
            raise ValueError(f"{where}: state.{key}: missing")
        value = state[key]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ValueError(f"{where}: state.{key}: expected {what}, got {_short_repr(value)}")
        return value

    epoch = need("epoch", int, "a non-negative integer")
    step = need("step", int, "a non-negative integer")
    for key, value in (("epoch", epoch), ("step", step)):
        if not 0 <= value < 2**53:
            raise ValueError(f"{where}: state.{key}: expected a non-negative integer, got {value}")
    history = need("history", list, "a list of epoch rows")
    if len(history) != epoch or not all(isinstance(r, dict) for r in history):
        raise ValueError(f"{where}: state.history: expected {epoch} epoch rows (one per epoch), got "
                         f"{len(history)}")
    best = need("best", dict, "an object {value, epoch}")
    if set(best) < {"value", "epoch"}:
        raise ValueError(f"{where}: state.best: expected keys value and epoch, got {sorted(best)}")
    if best["value"] is not None and not isinstance(best["value"], (int, float)):
        raise ValueError(f"{where}: state.best.value: expected a number, got {_short_repr(best['value'])}")
    if best["epoch"] is not None and (type(best["epoch"]) is not int or not 0 <= best["epoch"] <= epoch):
        raise ValueError(f"{where}: state.best.epoch: expected an epoch in [0, {epoch}], got "
                         f"{_short_repr(best['epoch'])}")
    need("config", dict, "an object")
    for key, wanted in (("optimizers", optimizers), ("schedulers", schedulers)):
        got = need(key, dict, "an object")
        for name in wanted:
            if name not in got:
                raise ValueError(f"{where}: state.{key}: no state for {key[:-1]} {name!r}")
            if not isinstance(got[name], dict):
                raise ValueError(f"{where}: state.{key}.{name}: expected an object")
    rng = need("rng", dict, "an object {python, numpy, torch}")
    for key in ("python", "numpy", "torch"):
        if key not in rng:
            raise ValueError(f"{where}: state.rng.{key}: missing")
    py = rng["python"]
    if (not isinstance(py, (list, tuple)) or len(py) != 3 or not isinstance(py[1], (list, tuple))
            or len(py[1]) != 625 or not all(type(v) is int and 0 <= v < 2**32 for v in py[1])):
        raise ValueError(f"{where}: state.rng.python: expected Python's Mersenne Twister state "
                         "(version, 625 32-bit words, gauss)")
    if not isinstance(rng["torch"], torch.Tensor) or rng["torch"].dtype != torch.uint8 or rng["torch"].ndim != 1:
        raise ValueError(f"{where}: state.rng.torch: expected a 1-d uint8 tensor")
    np_state = rng["numpy"]
    key = np_state.get("state", {}).get("key") if isinstance(np_state, dict) and isinstance(
        np_state.get("state"), dict) else None
    if not isinstance(key, list) or len(key) != 624 or not all(type(v) is int and 0 <= v < 2**32 for v in key):
        raise ValueError(f"{where}: state.rng.numpy: expected numpy's MT19937 state (624 32-bit words)")
    return state


def _short_repr(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."
