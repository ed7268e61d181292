"""CSV logs with growing columns, resume truncation, the progress line."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from facefactor.train.logging import CsvLog, Progress, TensorBoardLog, format_duration


def _read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_csv_columns_grow_and_reopen(tmp_path: Path) -> None:
    log = CsvLog(tmp_path / "log.csv", leading=("epoch", "step"))
    log.append({"epoch": 1, "step": 10, "train/loss": 0.5})
    log.append({"epoch": 2, "step": 20, "train/loss": 0.25, "val/loss": 0.3})  # a new column
    log.append({"epoch": 3, "step": 30, "train/loss": 0.125})
    rows = _read(tmp_path / "log.csv")
    assert list(rows[0]) == ["epoch", "step", "train/loss", "val/loss"]
    assert [r["val/loss"] for r in rows] == ["", "0.3", ""]
    assert float(rows[2]["train/loss"]) == 0.125
    again = CsvLog(tmp_path / "log.csv", leading=("epoch", "step"))
    again.truncate(lambda row: int(row["epoch"]) <= 2)
    again.append({"epoch": 3, "step": 31, "train/loss": 0.1})
    assert [(r["epoch"], r["step"]) for r in _read(tmp_path / "log.csv")] == [("1", "10"), ("2", "20"), ("3", "31")]


def test_progress_plain_lines_at_tenths() -> None:
    out = io.StringIO()
    bar = Progress(20, desc="epoch 1/3", unit="batches", stream=out, lines=10)
    for _ in range(20):
        bar.update(1, "loss 0.1")
    bar.close("loss 0.05")
    text = out.getvalue()
    lines = text.splitlines()
    assert "\r" not in text and "\x1b" not in text  # not a terminal: whole lines only, no redraws
    assert len(lines) == 9 + 1  # 2/20, 4/20, ..., 18/20, then the summary
    # tqdm's text of the bar: name, percentage, bar, count, elapsed<ETA, rate, the running loss
    assert lines[0].startswith("epoch 1/3:  10%|#") and "| 2/20 [00:00<00:00," in lines[0]
    assert lines[0].endswith("batches/s, loss 0.1]")
    assert lines[4].startswith("epoch 1/3:  50%|#####") and "| 10/20 [" in lines[4]
    assert lines[-1].startswith("epoch 1/3: 20/20 batches in ") and lines[-1].endswith(" s  loss 0.05")


def test_progress_on_a_terminal_is_a_tqdm_bar() -> None:
    out = io.StringIO()
    bar = Progress(3, desc="e", unit="batches", stream=out, tty=True, min_interval=0.0, lines=10)
    for _ in range(3):
        bar.update(1, "loss 1")
    bar.close("done")
    text = out.getvalue()
    assert "\r" in text and "| 3/3 [" in text and "loss 1" in text  # redrawn in place by tqdm
    assert text.count("\n") == 1 and text.endswith("e: 3/3 batches in 0.0 s  done\n")


def test_progress_quiet_and_interval_lines(monkeypatch) -> None:
    out = io.StringIO()
    monkeypatch.setenv("FACEFACTOR_QUIET", "1")
    bar = Progress(5, desc="q", stream=out, tty=True, lines=10)
    for _ in range(5):
        bar.update(1)
    bar.close("x")
    assert out.getvalue() == ""
    monkeypatch.delenv("FACEFACTOR_QUIET")
    bar = Progress(None, desc="import", unit="meshes", stream=out, interval=0.0)  # no total: no ETA
    bar.update(2)
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("import: 2meshes [") and lines[1].startswith("import: 2 meshes in ")
    # a long step in a log: a line at a status change once the interval has passed
    out = io.StringIO()
    bar = Progress(3, desc="linear fit", unit="steps", stream=out, interval=0.0)
    bar.set("expression basis")
    bar.update(1)
    bar.set("identity basis")
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 4 and lines[0].startswith("linear fit:   0%|") and lines[0].endswith("expression basis]")
    assert "| 1/3 [" in lines[2] and lines[2].endswith("identity basis]")
    assert lines[3].startswith("linear fit: 1/3 steps in ")


def test_format_duration_and_disabled_tensorboard(tmp_path: Path) -> None:
    assert format_duration(83.2) == "01:23"
    assert format_duration(4000) == "1:06:40"
    assert format_duration(float("inf")) == "?"
    board = TensorBoardLog(tmp_path / "tb", enabled=False)
    board.scalars({"a": 1.0}, 0)
    board.close()
    assert not board.active and not (tmp_path / "tb").exists()
