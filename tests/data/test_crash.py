"""SIGKILL at random moments of ``data synth``, ``data import`` and ``train``, then the same command
again: the output is complete and identical to an uninterrupted run's, or refused with one clear
line; and right after the kill nothing half-written is taken for a valid store or run.

The commands run in forked children of the test process (no interpreter start-up per try), killed
after a delay drawn uniformly from [0, 1.1 x an uninterrupted forked run's time]; the re-run happens here.
``bench/crash.py`` runs more seeds and kinds.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from facefactor._testing.crash import crash_trials, run_digest, store_digest
from facefactor.cli.main import main

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory) -> Path:
    from facefactor.data.synth import SynthConfig, synthesize

    return synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24),
                      tmp_path_factory.mktemp("crash") / "store", progress=lambda m: None)


def test_crash_synth(tmp_path, capsys):
    argv = lambda out: ["data", "synth", "fw", str(out), "--source", "procedural", "--ids", "2",  # noqa: E731
                        "--resolution", "24"]
    counts = crash_trials(tmp_path, "synth", argv, store_digest, capsys, SEEDS)
    assert sum(counts.values()) == 2 * len(SEEDS)


def test_crash_import(tmp_path, tiny_store, capsys):
    exported = tmp_path / "exported"
    assert main(["data", "export", str(tiny_store), str(exported), "--indices", "0-29"]) == 0
    argv = lambda out: ["data", "import", "manifest", str(exported / "manifest.csv"), str(out),  # noqa: E731
                        "--quiet"]
    counts = crash_trials(tmp_path, "import", argv, store_digest, capsys, SEEDS)
    assert sum(counts.values()) == 2 * len(SEEDS)


def test_crash_train(tmp_path, tiny_store, capsys):
    argv = lambda out: ["train", "pca", str(tiny_store), "--out", str(out), "latent=3"]  # noqa: E731
    counts = crash_trials(tmp_path, "train", argv, run_digest, capsys, SEEDS)
    assert sum(counts.values()) == 2 * len(SEEDS)
