"""The crash harness shared by ``tests/data/test_crash.py`` and ``bench/crash.py``; not part of the
public API: run a CLI command in a forked child, SIGKILL it after a delay, check that what it left
is absent or whole, run it again and compare with an uninterrupted run's output (a digest).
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
import torch

__all__ = ["killed", "store_digest", "run_digest", "close", "crash_trials"]


def main(argv: list[str]) -> int:
    """The ``facefactor`` entry point (imported on first call: the CLI is the layer above this)."""
    from facefactor.cli.main import main as cli

    return cli(argv)


def _quiet_main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    os._exit(main(argv))


def killed(argv: list[str], delay: float) -> int:
    """Run ``main(argv)`` in a forked child and SIGKILL it after ``delay`` seconds (if still running)."""
    child = multiprocessing.get_context("fork").Process(target=_quiet_main, args=(argv,))
    child.start()
    child.join(delay)
    if child.is_alive():
        os.kill(child.pid, signal.SIGKILL)
        child.join()
    return child.exitcode


def store_digest(path: Path) -> dict:
    """What must not change between two writes of the store ``path`` (its name and time aside)."""
    from facefactor.data import Store

    s = Store.open(path)
    meta = {k: v for k, v in s.meta.items() if k != "name"}  # (the name is the folder's, by default)
    meta["provenance"] = {k: v for k, v in meta.get("provenance", {}).items() if k != "created"}
    return {"vertices": np.asarray(s.vertices).tobytes(), "faces": np.asarray(s.faces).tobytes(),
            "samples": (path / "samples.csv").read_bytes(), "meta": json.dumps(meta, sort_keys=True, default=str),
            "splits": (path / "splits.json").read_bytes() if (path / "splits.json").exists() else b""}


def run_digest(path: Path) -> dict:
    """The trained model of the run ``path``: ``{name: (dtype, shape, bytes)}`` of its state."""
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
        assert digest is run_digest, f"{out} exists but is not a valid store: {err}"
        assert not (out / "model.json").exists() or not (out / "model.safetensors").exists(), err
        return "unfinished run"
    assert same(got, reference), f"{out} was taken for complete but differs from the uninterrupted output"
    return "complete"


def close(got: dict, reference: dict) -> bool:
    """Equal to float rounding (a run digest: ``{name: (dtype, shape, bytes)}``)."""
    if got.keys() != reference.keys():
        return False
    for k in reference:
        a, b = (np.frombuffer(x[2], np.dtype(x[0])) for x in (got[k], reference[k]))
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-5, atol=1e-6):
            return False
    return True


def crash_trials(tmp_path: Path, name: str, argv_for, digest, capsys, seeds: tuple[int, ...] = (0, 1, 2), exact: bool = True) -> dict:
    """Kill ``argv_for(out)`` once per seed and re-run it; returns the counts (asserting as it goes).
    ``capsys``: anything with ``readouterr().err`` (pytest's, or bench/crash.py's); ``exact``:
    outputs must be bit-identical (else equal to float rounding: a neural run)."""
    same = (lambda a, b: a == b) if exact else close
    ref_out = tmp_path / f"{name}-ref"
    assert main(argv_for(ref_out)) == 0
    reference = digest(ref_out)
    t0 = time.perf_counter()  # the time of a forked run (warm imports), to draw the kill moments from
    assert killed(argv_for(tmp_path / f"{name}-timed"), 600.0) == 0
    duration = time.perf_counter() - t0
    assert same(digest(tmp_path / f"{name}-timed"), reference)
    trace = []
    counts = {"killed": 0, "finished_before_kill": 0, "rerun_identical": 0, "rerun_refused": 0}
    for seed in seeds:
        out = tmp_path / f"{name}-{seed}"
        delay = random.Random(f"{name}:{seed}").uniform(0.0, 1.1 * duration)
        code = killed(argv_for(out), delay)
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
            assert close(digest(out), reference), f"seed {seed}: the resumed run differs beyond rounding"
        else:
            assert same(digest(out), reference), f"seed {seed}: the output differs from the uninterrupted run's"
        leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
        assert not leftovers, leftovers
    print(f"\ncrash {name}: {counts} (uninterrupted {duration:.2f} s; delay, exit code: {trace})")
    return counts
