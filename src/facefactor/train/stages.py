"""What every neural method's ``train_model`` shares around the :class:`Trainer`.

- :func:`train_config_of`: the shared loop's settings (:class:`TrainConfig`) of a method's config,
  with per-stage changes;
- :func:`holdout`: a seeded validation subset of the training samples;
- :func:`restore_best`: the best checkpoint back into the model at the end of a run;
- :class:`Stage` and :func:`run_stages`: multi-stage schedules, each stage a :class:`Trainer` run
  in its own directory with its own optimizers (DR-VAE's phases, Jiang et al. 2019 §3.4; VAE-GAN's
  discriminator pre-training then joint training, Gu 2024 §3.2; SAE then cGAN, Abrevaya et al.).

Shapes and orders are those of the original per-method code, so a method trained through these
helpers gives bit for bit the results it gave before.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
from torch import nn

from facefactor.train.checkpoint import load_checkpoint
from facefactor.train.trainer import (LossFn, TrainConfig, Trainer, TrainResult, TrainStep, make_optimizer,
                                      make_scheduler)

__all__ = ["Stage", "holdout", "restore_best", "run_stages", "train_config_of"]


def train_config_of(config: Any, **changes: Any) -> TrainConfig:
    """The :class:`TrainConfig` fields of ``config`` (a method config that extends it), then
    ``changes`` (e.g. a stage's own ``epochs`` and ``batch_size``).

    Raises:
        TypeError: ``changes`` names a field TrainConfig does not have.
    """
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise TypeError(f"train_config_of: TrainConfig has no field {', '.join(unknown)}")
    return TrainConfig(**{**{n: getattr(config, n) for n in names}, **changes})


def holdout(indices: np.ndarray, fraction: float, seed: int, stream: int, who: str, *,
            groups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Split training samples into the ones fitted and a validation subset.

    The subset is ``round(fraction * n)`` samples drawn by a permutation from the generator
    ``SeedSequence([seed, stream])``: ``stream`` is the method's own constant, so that two methods
    trained with one seed do not hold out the same samples by construction, and a method's split
    is a function of its seed alone.

    With ``groups`` (one label per index, e.g. the identity of each sample) whole groups are held
    out instead: ``round(fraction * number of groups)`` groups drawn the same way, so that the
    validation error measures generalisation to new identities, not to new faces of known ones.

    Args:
        indices: (n,) int64 sample indices.
        fraction: share held out, in [0, 1).
        seed: the run's seed.
        stream: the method's random stream (any int constant).
        who: the method, for the message.
        groups: optional (n,) labels of the samples; held out group by group.

    Returns:
        ``(fit, val)``: sorted int64 indices; ``val`` is empty for ``fraction == 0``.

    Raises:
        ValueError: the fraction leaves no sample (or group) to fit, or groups do not match.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, stream]))
    if groups is not None:
        groups = np.asarray(groups)
        if groups.shape != indices.shape:
            raise ValueError(f"{who}: expected one group label per index ({indices.size}), got {groups.shape}")
        names, inverse = np.unique(groups, return_inverse=True)
        n_val = int(round(fraction * names.size))
        if n_val >= names.size:
            raise ValueError(f"{who}: val_fraction {fraction} leaves no training identities of {names.size}")
        held = np.isin(inverse, rng.permutation(names.size)[:n_val])
        return np.sort(indices[~held]), np.sort(indices[held])
    n_val = int(round(fraction * indices.size))
    if n_val >= indices.size:
        raise ValueError(f"{who}: val_fraction {fraction} leaves no training samples of {indices.size}")
    perm = rng.permutation(indices.size)
    return np.sort(indices[perm[n_val:]]), np.sort(indices[perm[:n_val]])


def restore_best(model: nn.Module, run_dir: str | Path, result: TrainResult, enabled: bool = True) -> bool:
    """Load ``run_dir/checkpoints/best`` into ``model`` when the run measured a best epoch.

    Args:
        model: the trained model (changed in place).
        run_dir: the Trainer's run directory.
        result: what :meth:`Trainer.fit` returned.
        enabled: the config's ``keep_best`` (and whether there was validation).

    Returns:
        Whether the best checkpoint was loaded.
    """
    if not enabled or result.best_epoch is None:
        return False
    model.load_state_dict(load_checkpoint(Path(run_dir) / "checkpoints" / "best").model_state)
    return True


@dataclass
class Stage:
    """One stage of a schedule: a :class:`Trainer` run of its own.

    Attributes:
        name: the stage's directory under the run directory ("" for the run directory itself).
        data: the training dataset, or a callable making it when the stage starts (after the
            stages before it: e.g. the codes of a trained autoencoder).
        optimizers: one ``(parameters, OptimizerConfig)`` pair, ``parameters`` a callable giving
            the parameters when the stage starts (the Trainer's "main" optimizer),
            or a dict of them by name (for a ``step`` that calls ``ctx.optimize(name, loss)``);
            each gets the scheduler its config asks for over the stage's epochs.
        loss_fn / step: what the Trainer minimises (exactly one).
        config: changes to the method config's :class:`TrainConfig` fields for this stage
            (``epochs``, ``batch_size``, ...); a stage of 0 epochs is skipped.
        trainer_kwargs: further :class:`Trainer` arguments (``val_data``, ``val_fn``, ``best_metric``).
        restore_best: after the stage, load its best checkpoint into the model (:func:`restore_best`;
            early stopping stage by stage, so the next stage starts from the best model).
    """

    name: str
    data: Any
    optimizers: Any
    loss_fn: LossFn | None = None
    step: TrainStep | None = None
    config: Mapping[str, Any] = field(default_factory=dict)
    trainer_kwargs: Mapping[str, Any] = field(default_factory=dict)
    restore_best: bool = False


def run_stages(model: nn.Module, config: Any, run_dir: str | Path, stages: Iterable[Stage]
               ) -> dict[str, TrainResult]:
    """Train ``model`` through ``stages`` in order; ``config`` is the method's config (a
    :class:`TrainConfig` extension). A resumed run (``resume=true``) resumes each stage: finished
    ones are restored from their last checkpoint and skip their epochs.

    Returns:
        ``{stage name: TrainResult}`` of the stages that ran.
    """
    results: dict[str, TrainResult] = {}
    stages = list(stages)
    for k, stage in enumerate(stages):
        cfg = train_config_of(config, **dict(stage.config))
        if cfg.epochs <= 0:
            continue
        specs = stage.optimizers
        single = isinstance(specs, tuple)
        named = {"main": specs} if single else dict(specs)
        optimizers, schedulers = {}, {}
        for key, (params, opt_cfg) in named.items():
            optimizers[key] = make_optimizer(params(), opt_cfg)
            sched = make_scheduler(optimizers[key], opt_cfg, cfg.epochs)
            if sched is not None:
                schedulers[key] = sched
        data = stage.data() if callable(stage.data) else stage.data
        trainer = Trainer(model, data, cfg, Path(run_dir) / stage.name if stage.name else Path(run_dir),
                          loss_fn=stage.loss_fn, step=stage.step,
                          optimizers=optimizers["main"] if single else optimizers,
                          schedulers=(schedulers.get("main") if single else (schedulers or None)),
                          label=f"stage {k + 1}/{len(stages)} {Path(stage.name).name}" if stage.name else "",
                          **dict(stage.trainer_kwargs))
        results[stage.name] = trainer.fit()
        if stage.restore_best:
            restore_best(model, trainer.run_dir, results[stage.name], cfg.keep_best)
    return results
