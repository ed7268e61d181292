"""SIGKILL at random moments of ``data synth``, ``data import`` and ``train``, then the same command
again: the output is complete and identical to an uninterrupted run's, or refused with one clear
line; and right after the kill nothing half-written is taken for a valid store or run.

The commands run in forked children of the test process (no interpreter start-up per try), killed
after a delay drawn uniformly from [0, 1.1 x an uninterrupted forked run's time]; the re-run happens here.
``bench/crash.py`` runs more seeds and kinds.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import random
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.cli.main import main

SEEDS = (0, 1, 2)


def _quiet_main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    os._exit(main(argv))


def _killed(argv: list[str], delay: float) -> int:
    """Run ``main(argv)`` in a forked child and SIGKILL it after ``delay`` seconds (if still running)."""
    child = multiprocessing.get_context("fork").Process(target=_quiet_main, args=(argv,))
    child.start()
    child.join(delay)
    if child.is_alive():
        os.kill(child.pid, signal.SIGKILL)
        child.join()
    return child.exitcode


def _store_digest(path: Path) -> dict:
    from facefactor.data import Store

    s = Store.open(path)
    meta = {k: v for k, v in s.meta.items() if k != "name"}  # (the name is the folder's, by default)
    meta["provenance"] = {k: v for k, v in meta.get("provenance", {}).items() if k != "created"}
    return {"vertices": np.asarray(s.vertices).tobytes(), "faces": np.asarray(s.faces).tobytes(),
            "samples": (path / "samples.csv").read_bytes(), "meta": json.dumps(meta, sort_keys=True, default=str),
            "splits": (path / "splits.json").read_bytes() if (path / "splits.json").exists() else b""}


def _run_digest(path: Path) -> dict:
    from facefactor.models import load_model

    model = load_model(path)
    return {k: (str(v.numpy().dtype), v.shape, v.numpy().tobytes()) for k, v in model.state_dict().items()}


def _valid_or_absent(out: Path, digest, reference, same) -> str:
    """Right after a kill: the output is absent (or an unfinished run without a model), or whole."""
    if not out.exists():
        return "absent"
    try:
        got = digest(out)
    except (FileNotFoundError, ValueError) as err:
        assert digest is _run_digest, f"{out} exists but is not a valid store: {err}"
        assert not (out / "model.json").exists() or not (out / "model.safetensors").exists(), err
        return "unfinished run"
    assert same(got, reference), f"{out} was taken for complete but differs from the uninterrupted output"
    return "complete"


def _close(got: dict, reference: dict) -> bool:
    """Equal to float rounding (a run digest: ``{name: (dtype, shape, bytes)}``)."""
    if got.keys() != reference.keys():
        return False
    for k in reference:
        a, b = (np.frombuffer(x[2], np.dtype(x[0])) for x in (got[k], reference[k]))
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-5, atol=1e-6):
            return False
    return True


def _crash_trials(tmp_path: Path, name: str, argv_for, digest, capsys, seeds=SEEDS, exact: bool = True) -> dict:
    """Kill ``argv_for(out)`` once per seed and re-run it; returns the counts (asserting as it goes).
    ``capsys``: anything with ``readouterr().err`` (pytest's, or bench/crash.py's); ``exact``:
    outputs must be bit-identical (else equal to float rounding: a neural run)."""
    same = (lambda a, b: a == b) if exact else _close
    ref_out = tmp_path / f"{name}-ref"
    assert main(argv_for(ref_out)) == 0
    reference = digest(ref_out)
    t0 = time.perf_counter()  # the time of a forked run (warm imports), to draw the kill moments from
    assert _killed(argv_for(tmp_path / f"{name}-timed"), 600.0) == 0
    duration = time.perf_counter() - t0
    assert same(digest(tmp_path / f"{name}-timed"), reference)
    trace = []
    counts = {"killed": 0, "finished_before_kill": 0, "rerun_identical": 0, "rerun_refused": 0}
    for seed in seeds:
        out = tmp_path / f"{name}-{seed}"
        delay = random.Random(f"{name}:{seed}").uniform(0.0, 1.1 * duration)
        code = _killed(argv_for(out), delay)
        trace.append((round(delay, 3), code))
        counts["killed" if code == -signal.SIGKILL else "finished_before_kill"] += 1
        state = _valid_or_absent(out, digest, reference, same)
        capsys.readouterr()
        again = main(argv_for(out))
        err = capsys.readouterr().err
        resumed = False
        if again == 0:
            counts["rerun_identical"] += 1
        else:
            lines = [ln for ln in err.splitlines() if ln.startswith("facefactor: error: ")]
            assert len(lines) == 1 and ("already" in lines[0] or "resume=true" in lines[0]), err
            assert state == "complete" or "resume=true" in lines[0], (state, err)
            counts["rerun_refused"] += 1
            if "resume=true" in lines[0]:  # a killed training run with a checkpoint: continue it
                assert main(argv_for(out) + ["resume=true"]) == 0
                counts["resumed"] = counts.get("resumed", 0) + 1
                resumed = True
        if resumed:  # the same arithmetic in another order of sessions: equal to float rounding
            assert _close(digest(out), reference), f"seed {seed}: the resumed run differs beyond rounding"
        else:
            assert same(digest(out), reference), f"seed {seed}: the output differs from the uninterrupted run's"
        leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
        assert not leftovers, leftovers
    print(f"\ncrash {name}: {counts} (uninterrupted {duration:.2f} s; delay, exit code: {trace})")
    return counts


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory) -> Path:
    from facefactor.data.synth import SynthConfig, synthesize

    return synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24),
                      tmp_path_factory.mktemp("crash") / "store", progress=lambda m: None)


def test_crash_synth(tmp_path, capsys):
    argv = lambda out: ["data", "synth", "fw", str(out), "--source", "procedural", "--ids", "2",  # noqa: E731
                        "--resolution", "24"]
    counts = _crash_trials(tmp_path, "synth", argv, _store_digest, capsys)
    assert sum(counts.values()) == 2 * len(SEEDS)


def test_crash_import(tmp_path, tiny_store, capsys):
    exported = tmp_path / "exported"
    assert main(["data", "export", str(tiny_store), str(exported), "--indices", "0-29"]) == 0
    argv = lambda out: ["data", "import", "manifest", str(exported / "manifest.csv"), str(out),  # noqa: E731
                        "--quiet"]
    counts = _crash_trials(tmp_path, "import", argv, _store_digest, capsys)
    assert sum(counts.values()) == 2 * len(SEEDS)


def test_crash_train(tmp_path, tiny_store, capsys):
    argv = lambda out: ["train", "pca", str(tiny_store), "--out", str(out), "latent=3"]  # noqa: E731
    counts = _crash_trials(tmp_path, "train", argv, _run_digest, capsys)
    assert sum(counts.values()) == 2 * len(SEEDS)
