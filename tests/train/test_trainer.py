"""The shared training loop: losses fall, runs repeat, logs and checkpoints, resume, phases."""

from __future__ import annotations

import csv
import json
import signal
from pathlib import Path

import pytest
import torch
from torch import nn

from facefactor.train import (
    OptimizerConfig,
    TrainConfig,
    Trainer,
    load_checkpoint,
    make_optimizer,
    make_scheduler,
)
from trainer_toy import DIM, DictDataset, kill_when, make_model, make_trainer, mse_loss

def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_loss_decreases_and_run_directory(tmp_path: Path) -> None:
    trainer = make_trainer(tmp_path / "run", epochs=6)
    result = trainer.fit()
    losses = [row["train/loss"] for row in result.history]
    assert result.epochs == 6 and result.steps == 6 * 5
    assert losses[-1] < 0.5 * losses[0]
    epochs = _rows(tmp_path / "run" / "log.csv")
    assert [int(r["epoch"]) for r in epochs] == list(range(1, 7))
    assert {"train/loss", "train/mae", "lr/main", "time/samples_per_s"} <= set(epochs[0])
    assert float(epochs[-1]["train/loss"]) == pytest.approx(losses[-1], rel=1e-12)
    # lr follows the exponential schedule, logged before each epoch's decay
    assert float(epochs[2]["lr/main"]) == pytest.approx(3e-2 * 0.9 ** 2)
    steps = _rows(tmp_path / "run" / "steps.csv")
    assert len(steps) == 30 and steps[-1]["step"] == "30"
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoints" / "last")
    assert ckpt.state["epoch"] == 6 and ckpt.state["step"] == 30
    for k, v in trainer.model.state_dict().items():
        assert torch.equal(ckpt.model_state[k], v)
    # the best checkpoint is the epoch with the lowest train loss (no validation data)
    best = load_checkpoint(tmp_path / "run" / "checkpoints" / "best")
    assert best.state["epoch"] == result.best_epoch == 1 + min(range(6), key=lambda i: losses[i])


def test_same_seed_same_losses_other_seed_differs(tmp_path: Path) -> None:
    a = make_trainer(tmp_path / "a", epochs=2, dropout=0.3).fit()
    b = make_trainer(tmp_path / "b", epochs=2, dropout=0.3).fit()
    c = make_trainer(tmp_path / "c", epochs=2, dropout=0.3, seed=8).fit()
    assert [r["train/loss"] for r in a.history] == [r["train/loss"] for r in b.history]
    assert _rows(tmp_path / "a" / "steps.csv") == _rows(tmp_path / "b" / "steps.csv")
    assert a.history[0]["train/loss"] != c.history[0]["train/loss"]


def test_epoch_order_is_a_function_of_seed_and_epoch(tmp_path: Path) -> None:
    seen: list[list[int]] = []

    def loss_fn(model, batch, info):
        seen.append(batch["index"].tolist())
        return mse_loss(model, batch, info)

    model = make_model()
    cfg = TrainConfig(epochs=2, batch_size=8, seed=3, progress=False, tensorboard=False)
    Trainer(model, DictDataset(20), cfg, tmp_path / "r", loss_fn=loss_fn,
            optimizers=torch.optim.SGD(model.parameters(), lr=0.1)).fit()
    first, second = sorted(sum(seen[:3], [])), sorted(sum(seen[3:], []))
    assert first == second == list(range(20))  # every sample once per epoch
    assert [len(b) for b in seen] == [8, 8, 4] * 2
    assert seen[:3] != seen[3:]  # reshuffled


def test_resume_in_process_equals_uninterrupted(tmp_path: Path) -> None:
    full = make_trainer(tmp_path / "full", epochs=4, dropout=0.2)
    full_result = full.fit()
    part = make_trainer(tmp_path / "part", epochs=2, dropout=0.2)
    part.fit()
    with open(tmp_path / "part" / "log.csv", "a") as fh:  # a row of an epoch the checkpoint lacks
        fh.write("3,15," + ",".join(["0.5"] * 5) + "\n")
    resumed = make_trainer(tmp_path / "part", epochs=4, dropout=0.2, resume=True)
    result = resumed.fit()
    assert result.resumed_from == 2 and result.epochs == 4
    for k, v in full.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[k], v), k
    assert [r["train/loss"] for r in result.history] == [r["train/loss"] for r in full_result.history]
    rows = _rows(tmp_path / "part" / "log.csv")
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    assert [float(r["train/loss"]) for r in rows] == [r["train/loss"] for r in full_result.history]


def test_existing_checkpoint_needs_resume(tmp_path: Path) -> None:
    make_trainer(tmp_path / "r", epochs=1).fit()
    with pytest.raises(FileExistsError, match="resume"):
        make_trainer(tmp_path / "r", epochs=2).fit()
    # resuming a finished run does nothing more
    again = make_trainer(tmp_path / "r", epochs=1, resume=True).fit()
    assert again.resumed_from == 1 and again.epochs == 1
    with pytest.warns(UserWarning, match="different config: batch_size 8 -> 4"):
        make_trainer(tmp_path / "r", epochs=1, batch_size=4, resume=True).fit()


def _train_until_hang(run: Path) -> None:
    torch.set_num_threads(1)
    make_trainer(run, epochs=4, dropout=0.2, hang_at=(1, 2)).fit()


def test_resume_after_sigkill_mid_epoch(tmp_path: Path) -> None:
    """A process killed in epoch 2 resumes from epoch 1's checkpoint to the same weights."""
    run = tmp_path / "killed"
    run.mkdir()
    code = kill_when(_train_until_hang, (run,), ready=(run / "hang").exists)
    assert code == -signal.SIGKILL
    state = json.loads((run / "checkpoints" / "last.json").read_text())["state"]
    assert state["epoch"] == 1  # killed mid-epoch 2: only epoch 1 saved
    assert len(_rows(run / "steps.csv")) == 5 + 2  # epoch 2 had logged two steps

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the killed process, so the arithmetic is the same
    try:
        resumed = make_trainer(run, epochs=4, dropout=0.2, resume=True)
        result = resumed.fit()
        reference = make_trainer(tmp_path / "reference", epochs=4, dropout=0.2)
        reference.fit()
    finally:
        torch.set_num_threads(threads)
    assert result.resumed_from == 1
    for k, v in reference.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[k], v, rtol=1e-6, atol=1e-7)
    steps = _rows(run / "steps.csv")
    assert [int(r["step"]) for r in steps] == list(range(1, 21))  # the partial epoch's rows were replaced


def test_validation_best_checkpoint_and_val_every(tmp_path: Path) -> None:
    model = make_model()
    opt = torch.optim.Adam(model.parameters(), lr=3e-2)
    cfg = TrainConfig(epochs=5, batch_size=8, val_every=2, progress=False, tensorboard=False)
    result = Trainer(model, DictDataset(32), cfg, tmp_path / "r", loss_fn=mse_loss, optimizers=opt,
                     val_data=DictDataset(12, seed=1)).fit()
    assert result.best_metric == "val/loss"
    with_val = [r["epoch"] for r in result.history if "val/loss" in r]
    assert with_val == [2, 4, 5]  # every 2 epochs and after the last
    # the validation loss is the sample-weighted mean over batches of 8 and 4
    data = DictDataset(12, seed=1)
    with torch.no_grad():
        expected = float((model(data.x) - data.y).square().mean())
    assert result.history[-1]["val/loss"] == pytest.approx(expected, rel=1e-5)
    best_vals = {r["epoch"]: r["val/loss"] for r in result.history if "val/loss" in r}
    assert result.best_epoch == min(best_vals, key=best_vals.get)
    assert load_checkpoint(tmp_path / "r" / "checkpoints" / "best").state["epoch"] == result.best_epoch


def test_val_start_keeps_epoch_0_when_training_only_worsens(tmp_path: Path) -> None:
    """With ``val_start`` the model before epoch 1 is a best candidate (epoch 0): a model
    that starts at the optimum and is pushed off it by a loss other than the validation's ends
    as it started; without, the best of the trained epochs is kept."""
    data = DictDataset(32)
    runs = {}
    for flag in (False, True):
        model = nn.Linear(DIM, 1)
        with torch.no_grad():  # the least-squares fit of the training data: val loss at its minimum
            x1 = torch.cat([data.x, torch.ones(len(data.x), 1)], 1)
            sol = torch.linalg.lstsq(x1, data.y).solution
            model.weight.copy_(sol[:-1].T)
            model.bias.copy_(sol[-1])
        start = {k: v.clone() for k, v in model.state_dict().items()}

        def away(m, batch, info):  # fits y + 1: every step moves the model off the optimum
            loss = (m(batch["x"]) - batch["y"] - 1.0).square().mean()
            return loss, {}

        cfg = TrainConfig(epochs=3, batch_size=8, progress=False, tensorboard=False, val_start=flag)
        result = Trainer(model, data, cfg, tmp_path / str(flag), loss_fn=away,
                         optimizers=torch.optim.SGD(model.parameters(), lr=0.05), val_data=data,
                         val_fn=lambda m, b, i: {"loss": (m(b["x"]) - b["y"]).square().mean()}).fit()
        runs[flag] = result
        best = load_checkpoint(tmp_path / str(flag) / "checkpoints" / "best")
        assert best.state["epoch"] == result.best_epoch
        if flag:
            assert result.best_epoch == 0 and all(torch.equal(best.model_state[k], start[k]) for k in start)
    assert runs[False].best_epoch == 1 and runs[True].best_value < runs[False].best_value


def test_optimizers_step_only_their_parameters(tmp_path: Path) -> None:
    """Two optimizers, the second every other step: each updates only its parameters."""
    a, b = nn.Linear(DIM, 1), nn.Linear(DIM, 1)
    model = nn.ModuleDict({"a": a, "b": b})
    counts = {"a": 0, "b": 0}

    def loss_a(m, batch, info):
        counts["a"] += 1
        return (m["a"](batch["x"]) - batch["y"]).square().mean() + 0 * m["b"](batch["x"]).sum(), {}

    def loss_b(m, batch, info):
        counts["b"] += 1
        return (m["b"](batch["x"]) + batch["y"]).square().mean(), {"size": float(info.batch_size)}

    b_before = [p.detach().clone() for p in b.parameters()]
    opt_a = torch.optim.SGD(a.parameters(), lr=0.1)
    opt_b = torch.optim.SGD(b.parameters(), lr=0.0)  # b never moves, though loss_a reaches it
    def step(ctx, batch):  # a custom step: "a" every step, then "b" every other step
        loss, _ = loss_a(ctx.model, batch, ctx.info)
        ctx.optimize("a", loss)
        logs = {"a/loss": loss.detach()}
        if ctx.info.step % 2 == 0:
            loss, extra = loss_b(ctx.model, batch, ctx.info)
            ctx.optimize("b", loss)
            logs.update({"b/loss": loss.detach(), **{f"b/{k}": v for k, v in extra.items()}})
        return logs

    cfg = TrainConfig(epochs=2, batch_size=8, progress=False, tensorboard=False)
    result = Trainer(model, DictDataset(24), cfg, tmp_path / "r", step=step,
                     optimizers={"a": opt_a, "b": opt_b}).fit()
    assert counts == {"a": 6, "b": 3}  # steps 0..5; b on 0, 2, 4
    assert {"train/a/loss", "train/b/loss", "train/b/size", "lr/a", "lr/b"} <= set(result.history[0])
    for p, q in zip(b.parameters(), b_before):
        assert torch.equal(p, q)
    assert result.history[-1]["train/a/loss"] < result.history[0]["train/a/loss"]


def test_optimizer_config_and_schedules() -> None:
    model = make_model()
    opt = make_optimizer(model.parameters(), OptimizerConfig(name="sgd", lr=0.1, momentum=0.5))
    assert isinstance(opt, torch.optim.SGD) and opt.param_groups[0]["momentum"] == 0.5
    sched = make_scheduler(opt, OptimizerConfig(name="sgd", lr=0.1, schedule="step", step_size=2, gamma=0.5), 10)
    lrs = []
    for _ in range(5):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs == pytest.approx([0.1, 0.1, 0.05, 0.05, 0.025])
    assert make_scheduler(opt, OptimizerConfig(), 10) is None
    with pytest.raises(ValueError, match="optimizer.name"):
        make_optimizer(model.parameters(), OptimizerConfig(name="lbfgs"))
    with pytest.raises(ValueError, match="optimizer.schedule"):
        OptimizerConfig(schedule="linear").validate()


def test_bad_arguments(tmp_path: Path) -> None:
    model = make_model()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    cfg = TrainConfig(progress=False, tensorboard=False)
    with pytest.raises(ValueError, match="exactly one of loss_fn and step"):
        Trainer(model, DictDataset(4), cfg, tmp_path, optimizers=opt)
    with pytest.raises(ValueError, match="empty"):
        Trainer(model, DictDataset(0), cfg, tmp_path, loss_fn=mse_loss, optimizers=opt)
    with pytest.raises(ValueError, match="config batch_size"):
        TrainConfig(batch_size=0).validate()
    with pytest.raises(ValueError, match="config device: unknown"):
        Trainer(model, DictDataset(4), TrainConfig(device="tpu9"), tmp_path, loss_fn=mse_loss, optimizers=opt)


def test_non_finite_loss_stops_the_run(tmp_path: Path) -> None:
    model = make_model()

    def bad(m, batch, info):
        loss, logs = mse_loss(m, batch, info)
        return loss * (float("nan") if info.step == 2 else 1.0), logs

    cfg = TrainConfig(epochs=1, batch_size=4, progress=False, tensorboard=False)
    trainer = Trainer(model, DictDataset(16), cfg, tmp_path, loss_fn=bad,
                      optimizers=torch.optim.SGD(model.parameters(), lr=0.1))
    with pytest.raises(FloatingPointError, match="epoch 1, step 2"):
        trainer.fit()


def test_grad_clip_limits_the_update(tmp_path: Path) -> None:
    model = nn.Linear(DIM, 1)
    before = [p.detach().clone() for p in model.parameters()]

    def big(m, batch, info):
        return 1e4 * (m(batch["x"]) - batch["y"]).square().mean(), {}

    cfg = TrainConfig(epochs=1, batch_size=40, grad_clip=1.0, shuffle=False, progress=False, tensorboard=False)
    Trainer(model, DictDataset(40), cfg, tmp_path, loss_fn=big, optimizers=torch.optim.SGD(model.parameters(), lr=1.0)).fit()
    moved = torch.cat([(p.detach() - q).reshape(-1) for p, q in zip(model.parameters(), before)])
    assert moved.norm() == pytest.approx(1.0, rel=1e-5)  # one SGD step of a clipped unit gradient


def test_progress_goes_to_stderr_as_plain_lines(tmp_path: Path, capsys) -> None:
    model = make_model()
    cfg = TrainConfig(epochs=2, batch_size=4, progress=True, tensorboard=False)
    Trainer(model, DictDataset(40), cfg, tmp_path, loss_fn=mse_loss,
            optimizers=torch.optim.SGD(model.parameters(), lr=0.1)).fit()
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert "\r" not in err  # not a terminal: no redraws
    assert any(line.startswith("epoch 1/2:  10%|#") and "| 1/10 [" in line and "loss" in line for line in lines)
    assert lines[-1].startswith("epoch 2/2: 10/10 batches in ") and "samples/s" in lines[-1]
    assert "run ETA 00:00" in lines[-1]


# ---------------------------------------------------------------------------------------------
# A damaged checkpoint: one error naming the file and the field, never a restart from epoch 1


@pytest.mark.parametrize("lost", [".json", ".safetensors"])
def test_resume_from_an_incomplete_checkpoint_is_an_error(tmp_path: Path, lost: str) -> None:
    run = tmp_path / "r"
    make_trainer(run, epochs=2).fit()
    rows = _rows(run / "log.csv")
    (run / "checkpoints" / f"last{lost}").unlink()
    other = ".safetensors" if lost == ".json" else ".json"
    for resume in (True, False):
        with pytest.raises(ValueError, match=rf"checkpoints/last: incomplete checkpoint: last\{lost} is missing "
                                             rf"\(last\{other} is there\); the run cannot resume from it"):
            make_trainer(run, epochs=3, resume=resume).fit()
    assert _rows(run / "log.csv") == rows  # nothing appended


def _damage_state(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    edit(doc["state"])
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.update(epoch="2"), r"state.epoch: expected a non-negative integer, got '2'"),
    (lambda s: s.update(epoch=-1), r"state.epoch: expected a non-negative integer, got -1"),
    (lambda s: s.update(epoch=7), r"state.history: expected 7 epoch rows \(one per epoch\), got 2"),
    (lambda s: s.pop("step"), r"state.step: missing"),
    (lambda s: s.update(config=[1]), r"state.config: expected an object"),
    (lambda s: s["rng"].pop("numpy"), r"state.rng.numpy: missing"),
    (lambda s: s["rng"]["python"]["__tuple__"][1]["__tuple__"].pop(), r"state.rng.python: expected Python's"),
    (lambda s: s["rng"]["numpy"]["state"].update(key=[1, 2]), r"state.rng.numpy: expected numpy's MT19937"),
    (lambda s: s["optimizers"].clear(), r"state.optimizers: no state for optimizer 'main'"),
    (lambda s: s["optimizers"]["main"].update(param_groups=5), r"state.optimizers.main: cannot be restored"),
    (lambda s: s.update(best={"value": "x", "epoch": 1}), r"state.best.value: expected a number"),
    (lambda s: s.update(history={"__tuple__": 3}), r"state: malformed encoding"),
])
def test_resume_from_a_damaged_state_names_the_field(tmp_path: Path, edit, match) -> None:
    run = tmp_path / "r"
    make_trainer(run, epochs=2).fit()
    _damage_state(run / "checkpoints" / "last.json", edit)
    with pytest.raises(ValueError, match=r"checkpoints/last.json: " + match):
        make_trainer(run, epochs=3, resume=True).fit()


@pytest.mark.parametrize("damage, match", [
    (lambda b: b"", r"not a safetensors file \(empty file\)"),
    (lambda b: b[:5], r"not a safetensors file \(5 bytes, shorter than the 8-byte header length\)"),
    (lambda b: b[:len(b) // 2], r"(runs past the end|outside the \d+ bytes of data)"),
    (lambda b: (2**62).to_bytes(8, "little") + b[8:], r"the header length 4611686018427387904 runs past the end"),
    (lambda b: b"\x80\x04" + b[2:], r"a Python pickle; facefactor reads only safetensors and JSON, never pickle"),
    (lambda b: b"PK\x03\x04" + b[4:], r"a zip archive \(a torch.save file\?\)"),
    (lambda b: len(b"[1]").to_bytes(8, "little") + b"[1]", r"the header is a JSON list, not an object"),
])
def test_resume_from_a_broken_safetensors_is_one_error(tmp_path: Path, damage, match) -> None:
    run = tmp_path / "r"
    make_trainer(run, epochs=1).fit()
    w = run / "checkpoints" / "last.safetensors"
    w.write_bytes(damage(w.read_bytes()))
    with pytest.raises(ValueError, match=r"last.safetensors: .*" + match):
        make_trainer(run, epochs=2, resume=True).fit()
def test_epoch_evaluation_logs_every_epoch_and_leaves_training_unchanged(tmp_path: Path) -> None:
    from facefactor.train import epoch_evaluation

    data = DictDataset(40, seed=3)
    seen: list[bool] = []

    def held_out(model: nn.Module) -> dict[str, float]:
        seen.append(model.training)
        torch.randn(5)     # a draw inside the evaluation must not move the training's random stream
        return {"mse": float(((model(data.x) - data.y) ** 2).mean())}

    plain = make_trainer(tmp_path / "plain", epochs=3, dropout=0.3).fit()
    with epoch_evaluation(held_out):
        hooked = make_trainer(tmp_path / "hooked", epochs=3, dropout=0.3)
        result = hooked.fit()
    assert seen == [False] * 3                                   # in eval mode, once per epoch
    assert [r["train/loss"] for r in plain.history] == [r["train/loss"] for r in result.history]
    rows = _rows(tmp_path / "hooked" / "log.csv")
    with torch.no_grad():
        final = float(((hooked.model.eval()(data.x) - data.y) ** 2).mean())
    assert float(rows[-1]["eval/mse"]) == pytest.approx(final, rel=1e-6)
    assert "eval/mse" not in _rows(tmp_path / "plain" / "log.csv")[0]
    with pytest.raises(TypeError, match="expected a callable"):
        with epoch_evaluation(3):  # type: ignore[arg-type]
            pass


def test_stages_name_themselves_in_the_progress_lines(tmp_path: Path, capsys) -> None:
    """run_stages labels each stage's epoch lines ("stage 2/2 joint: epoch 1/1"), so a schedule of
    phases (DR-VAE, VAE-GAN) never prints anonymous "epoch 1/3" lines."""
    from facefactor.train import OptimizerConfig, Stage, TrainConfig, run_stages

    model = make_model()
    opt = (lambda: model.parameters(), OptimizerConfig(name="sgd", lr=0.05))
    cfg = TrainConfig(epochs=1, batch_size=10, tensorboard=False)
    run_stages(model, cfg, tmp_path, [Stage("a/pretrain", DictDataset(40), opt, loss_fn=mse_loss),
                                      Stage("joint", DictDataset(40), opt, loss_fn=mse_loss, config={"epochs": 2})])
    lines = capsys.readouterr().err.strip().splitlines()
    done = [line for line in lines if " batches in " in line]
    assert [line.split(": ")[0] for line in done] == ["stage 1/2 pretrain", "stage 2/2 joint", "stage 2/2 joint"]
    assert done[0].startswith("stage 1/2 pretrain: epoch 1/1: 4/4 batches in ")
    assert done[2].startswith("stage 2/2 joint: epoch 2/2: 4/4 batches in ")
    assert all(line.startswith("stage ") for line in lines)  # every line names its stage
def _diverging_run(run_dir: Path, *, val_start: bool, epochs: int = 3, resume: bool = False, patience: int = 0):
    """Training on the toy function while validating on its negation: every epoch makes the
    validation loss worse than the starting model's."""
    from facefactor.train import Stage, run_stages

    model = make_model(dropout=0.3)
    val = DictDataset(16, seed=0)
    val.y = -val.y
    cfg = TrainConfig(epochs=epochs, batch_size=8, seed=3, progress=False, tensorboard=False, device="cpu",
                      val_start=val_start, resume=resume, patience=patience)
    stage = Stage("", DictDataset(32), (model.parameters, OptimizerConfig(lr=3e-2)), loss_fn=mse_loss,
                  trainer_kwargs={"val_data": val}, restore_best=True)
    return model, val, run_stages(model, cfg, run_dir, [stage])[""]


def test_val_start_makes_the_starting_model_a_best_candidate(tmp_path: Path) -> None:
    start = make_model(dropout=0.3).state_dict()
    model, val, result = _diverging_run(tmp_path / "a", val_start=True)
    model.eval()
    with torch.no_grad():
        start_loss = float((nn.Sequential(*model)(val.x) - val.y).square().mean())
    assert result.best_epoch == 0 and result.start is not None
    assert result.start["val/loss"] == pytest.approx(start_loss, rel=1e-6)
    assert all(r["val/loss"] > result.start["val/loss"] for r in result.history)
    # Stage(restore_best=True) put the starting weights back, exactly
    assert all(torch.equal(v, start[k]) for k, v in model.state_dict().items())
    # the training itself is what it is without val_start (dropout draws included)
    plain_model, _, plain = _diverging_run(tmp_path / "b", val_start=False)
    assert [r["train/loss"] for r in plain.history] == [r["train/loss"] for r in result.history]
    assert plain.best_epoch == 1 and plain.start is None
    last = load_checkpoint(tmp_path / "a" / "checkpoints" / "last").model_state
    assert all(torch.equal(last[k], v) for k, v in load_checkpoint(
        tmp_path / "b" / "checkpoints" / "last").model_state.items())
    # a resumed run keeps epoch 0 as its best and its start logs
    _, _, resumed = _diverging_run(tmp_path / "a", val_start=True, epochs=4, resume=True)
    assert resumed.resumed_from == 3 and resumed.best_epoch == 0 and resumed.start == result.start


def test_a_training_collate_does_not_touch_the_validation_batches(tmp_path: Path) -> None:
    """An augmentation given as ``collate_fn`` (e.g. part swapping) changes the training batches
    only: early stopping is measured on the validation faces as they are."""
    from torch.utils.data import default_collate

    def shifted(items):  # an "augmentation" that moves every target far away
        batch = default_collate(items)
        batch["y"] = batch["y"] + 100.0
        return batch

    val = DictDataset(16, seed=1)
    losses = {}
    for name, collate in (("plain", None), ("augmented", shifted)):
        model = make_model()
        trainer = Trainer(model, DictDataset(32), TrainConfig(epochs=1, batch_size=8, progress=False,
                                                              tensorboard=False),
                          tmp_path / name, loss_fn=mse_loss, optimizers=torch.optim.SGD(model.parameters(), lr=0.0),
                          val_data=val, collate_fn=collate)
        losses[name] = trainer.validate()["loss"]
    assert losses["augmented"] == pytest.approx(losses["plain"], rel=1e-12)


def test_patience_stops_a_run_that_only_worsens(tmp_path: Path) -> None:
    """patience=2 with the starting model best (epoch 0): the run ends after epoch 2 with the
    starting weights restored; the epochs it ran are those of the full run; resuming it with more
    epochs runs nothing."""
    start = make_model(dropout=0.3).state_dict()
    model, _, result = _diverging_run(tmp_path / "a", val_start=True, epochs=10, patience=2)
    assert result.stopped_early and result.epochs == 2 and len(result.history) == 2 and result.best_epoch == 0
    assert all(torch.equal(v, start[k]) for k, v in model.state_dict().items())
    _, _, full = _diverging_run(tmp_path / "b", val_start=True, epochs=10)
    assert not full.stopped_early and full.epochs == 10
    assert [r["train/loss"] for r in result.history] == [r["train/loss"] for r in full.history[:2]]
    _, _, again = _diverging_run(tmp_path / "a", val_start=True, epochs=12, patience=2, resume=True)
    assert again.history == result.history and again.stopped_early


def test_patience_needs_a_validation_metric(tmp_path: Path) -> None:
    """Without validation data the best metric is the training loss: patience never stops a run,
    and a negative patience is refused."""
    data = DictDataset(32)
    model = make_model()

    def worse(m, batch, info):  # the training loss grows every epoch: its best epoch is the first
        loss, logs = mse_loss(m, batch, info)
        return loss * (1 + info.epoch), logs

    cfg = TrainConfig(epochs=4, batch_size=8, progress=False, tensorboard=False, patience=1)
    result = Trainer(model, data, cfg, tmp_path / "r", loss_fn=worse,
                     optimizers=torch.optim.SGD(model.parameters(), lr=0.0)).fit()
    assert result.best_metric == "train/loss" and result.best_epoch == 1
    assert result.epochs == 4 and not result.stopped_early
    with pytest.raises(ValueError, match="patience: expected >= 0"):
        TrainConfig(patience=-1).validate()
