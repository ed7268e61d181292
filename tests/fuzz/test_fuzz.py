"""Every reader under a fixed, seeded fuzz budget: no input may raise anything but the library's own
errors (naming the file), allocate more than a bound or run longer than a bound (see facefactor._testing.fuzz).

The suite runs a few hundred mutations of the committed seed corpus per reader (a few seconds each);
``bench/fuzz.py`` runs longer, coverage-guided campaigns with atheris.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from facefactor._testing import fuzz as fuzzlib

CORPUS = Path(__file__).resolve().parent / "corpus"

#: Mutations per target in the suite (the seeds come first), and a wall-clock cap per target.
BUDGET = {"obj": 400, "ply": 400, "off": 400, "wrl": 400, "manifest": 300, "store_meta": 200,
          "store_samples": 200, "store_splits": 200, "model_json": 200, "model_weights": 200,
          "checkpoint_json": 100}
TIME_CAP_S = 5.0


def test_every_target_has_seeds_and_a_budget():
    names = set(fuzzlib.targets(CORPUS))
    assert names == set(BUDGET)
    for name in names:
        assert len(fuzzlib.seeds(fuzzlib.targets(CORPUS)[name])) >= 1, name


@pytest.mark.parametrize("name", sorted(BUDGET))
def test_fuzz_reader(name, tmp_path):
    target = fuzzlib.targets(CORPUS)[name]
    out = fuzzlib.fuzz(target, BUDGET[name], seed=20, folder=tmp_path, time_budget=TIME_CAP_S)
    assert out.tried >= min(BUDGET[name], 50), f"only {out.tried} inputs in {TIME_CAP_S} s"
    assert out.ok >= 1 and out.library_errors >= 1  # the seeds read; mutations are refused
    assert not out.findings, json.dumps(out.findings[:3], indent=1)


def test_the_seeds_are_valid_files(tmp_path):
    """Each seed reads without error (so the mutations start from real files), except the
    deliberately foreign ones."""
    for name, target in fuzzlib.targets(CORPUS).items():
        for data in fuzzlib.seeds(target):
            kind, detail = fuzzlib.run_one(target, data, tmp_path, memory=False)
            assert kind == "ok", (name, detail)


def test_the_harness_reports_what_it_should(tmp_path):
    """The checks themselves: a crash, a message naming no file and a slow input are findings."""
    import time

    def crash(folder, data):
        raise IndexError("boom")

    def anonymous(folder, data):
        raise ValueError("bad value")

    def slow(folder, data):
        time.sleep(fuzzlib.TIME_BOUND_S + 0.1)

    def named(folder, data):
        raise ValueError(f"{folder}/x.bin: bad")

    for run, kind in ((crash, "finding"), (anonymous, "finding"), (slow, "finding"), (named, "library")):
        t = fuzzlib.Target("t", "x.bin", run, (ValueError,))
        assert fuzzlib.run_one(t, b"", tmp_path, memory=False)[0] == kind, run.__name__
