"""Outputs facefactor writes: --overwrite replaces only what it wrote, one writer per output
(an exclusive lock naming its holder), and what a killed writer leaves is cleaned up by the next."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from facefactor._lock import OutputLockedError, lock_path, output_lock
from facefactor.cli.main import main
from facefactor.data import Store


def _import(manifest_csv: Path, out: Path, *extra: str) -> int:
    return main(["data", "import", "manifest", str(manifest_csv), str(out), "--quiet", *extra])


def test_import_overwrite_never_deletes_a_users_files(manifest_csv, tmp_path, capsys):
    out = tmp_path / "store"
    assert _import(manifest_csv, out) == 0
    assert json.loads((out / ".facefactor.json").read_text())["kind"] == "store"
    assert _import(manifest_csv, out, "--overwrite") == 0  # a store of ours: replaced
    (out / "thesis.tex").write_text("mine")  # a user's file beside meta.json
    capsys.readouterr()
    assert _import(manifest_csv, out, "--overwrite") == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "refusing to overwrite" in err and "(thesis.tex)" in err
    assert (out / "thesis.tex").read_text() == "mine" and len(Store.open(out)) == 6
    home = tmp_path / "home"  # a folder with a meta.json that facefactor did not write
    home.mkdir()
    (home / "meta.json").write_text('{"title": "my notes"}')
    (home / "a.txt").write_text("keep")
    assert _import(manifest_csv, home, "--overwrite") == 1
    assert "not a dataset store facefactor wrote" in capsys.readouterr().err and (home / "a.txt").exists()


def test_import_overwrite_never_replaces_its_source(manifest_csv, tmp_path, capsys):
    src = manifest_csv.parent
    for target in (src, src.parent):
        assert _import(manifest_csv, target, "--overwrite") == 1
        err = capsys.readouterr().err
        assert "refusing to overwrite" in err, err
    assert manifest_csv.exists() and (src / "meshes").is_dir()


def test_export_overwrite_replaces_only_an_export(manifest_csv, tmp_path, capsys):
    store = tmp_path / "data" / "store"
    sibling = tmp_path / "data" / "other.txt"
    assert _import(manifest_csv, store) == 0
    sibling.write_text("a sibling")
    out = tmp_path / "exp"
    assert main(["data", "export", str(store), str(out)]) == 0
    assert main(["data", "export", str(store), str(out), "--overwrite"]) == 0
    capsys.readouterr()
    # the parent of the source store (what deleted the store and its siblings before)
    assert main(["data", "export", str(store), str(tmp_path / "data"), "--overwrite"]) == 1
    assert "refusing to overwrite" in capsys.readouterr().err
    assert len(Store.open(store)) == 6 and sibling.read_text() == "a sibling"
    # the store itself, another store, a folder of the user's
    assert main(["data", "export", str(store), str(store), "--overwrite"]) == 1
    assert "refusing to overwrite" in capsys.readouterr().err
    other = tmp_path / "other"
    assert _import(manifest_csv, other) == 0
    capsys.readouterr()
    assert main(["data", "export", str(store), str(other), "--overwrite"]) == 1
    assert "it is a facefactor store, not a export" in capsys.readouterr().err
    (out / "notes.md").write_text("mine")
    assert main(["data", "export", str(store), str(out), "--overwrite"]) == 1
    assert "(notes.md)" in capsys.readouterr().err and (out / "notes.md").exists()


def test_a_second_writer_fails_naming_the_holder(manifest_csv, tmp_path, capsys):
    out = tmp_path / "store"
    with output_lock(out):
        holder = json.loads(lock_path(out).read_text())
        assert holder["pid"] == os.getpid()
        assert _import(manifest_csv, out) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"is being written by another facefactor process (pid {os.getpid()}" in err
        assert main(["data", "synth", "fw", str(out), "--source", "procedural", "--ids", "2",
                     "--resolution", "24"]) == 1
        assert f"(pid {os.getpid()}" in capsys.readouterr().err
        with pytest.raises(OutputLockedError, match=r"being written by another facefactor process \(pid \d+ on "):
            with output_lock(out):
                pass
        assert not out.exists()
    assert not lock_path(out).exists()  # released and removed
    assert _import(manifest_csv, out) == 0


def test_a_second_train_into_one_run_fails(tmp_path, capsys):
    from facefactor.data.synth import SynthConfig, synthesize

    store = synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24), tmp_path / "s",
                       progress=lambda m: None)
    run = tmp_path / "run"
    with output_lock(run):
        assert main(["train", "pca", str(store), "--out", str(run), "latent=2"]) == 1
        assert f"(pid {os.getpid()}" in capsys.readouterr().err
    assert not run.exists()
    assert main(["train", "pca", str(store), "--out", str(run), "latent=2"]) == 0


def test_a_killed_writers_lock_and_partial_folder_are_cleaned_up(tmp_path, capsys):
    out = tmp_path / "out"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from facefactor.data import StoreWriter
        w = StoreWriter({str(out)!r}, name='x', faces=np.array([[0, 1, 2]]), num_vertices=3)
        w.add(np.zeros((3, 3)), 'a', 'b')
        print(os.getpid(), flush=True)
        os._exit(9)  # killed: no clean-up runs
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert proc.returncode == 9, proc.stderr
    pid = int(proc.stdout.split()[0])
    partial = [p for p in tmp_path.iterdir() if p.name.startswith(".out.partial-")]
    assert len(partial) == 1 and lock_path(out).exists()
    from facefactor.data import StoreWriter

    capsys.readouterr()
    with StoreWriter(out, name="y", faces=np.array([[0, 1, 2]]), num_vertices=3) as w:
        w.add(np.ones((3, 3)), "a", "b")
    err = capsys.readouterr().err
    assert f"took over the stale lock of {out} (pid {pid} on " in err
    assert f"removed 1 folder(s) that an interrupted write of {out} left: {partial[0].name}" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert len(Store.open(out)) == 1
