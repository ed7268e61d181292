"""docs/python.md's code blocks run, in order, as they are written (in a temporary folder)."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

DOC = Path(__file__).resolve().parents[1] / "docs" / "python.md"


def test_python_tour_runs(tmp_path, monkeypatch, capsys) -> None:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    assert len(blocks) == 4
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning on the way (e.g. a non-writable array to torch)
        for block in blocks:
            exec(compile(block, str(DOC), "exec"), namespace)
    out = capsys.readouterr().out
    assert "linear" in out and "reconstruction error" in out and "test faces, mean error" in out
    import facefactor as ff

    a, b = ff.read_mesh("smile.obj"), ff.read_mesh("smile_stronger.obj")
    assert a.vertices.shape == b.vertices.shape and np.array_equal(a.faces, b.faces)
    assert np.abs(a.vertices - b.vertices).max() > 0.01  # the edit moved the face
    assert ff.read_mesh("id0001_anger.obj").n_vertices == a.n_vertices
    # the raw scan: fitted close to its points, then given another face's expression
    fitted, face = namespace["fitted"], namespace["face"]
    assert "mean residual" in out and fitted.residuals.mean() < 1.0
    smiling = ff.read_mesh("scan_smiling.obj")
    assert np.array_equal(smiling.faces, a.faces)
    assert np.linalg.norm(smiling.vertices - fitted.model_vertices, axis=1).mean() > 0.1  # the expression moved it


def test_top_level_names_resolve() -> None:
    import facefactor as ff

    for name in ff.__all__:
        assert getattr(ff, name) is not None, name
    assert ff.load is __import__("facefactor.models", fromlist=["load_model"]).load_model
    assert "transfer" in dir(ff)
    try:
        ff.no_such_name
    except AttributeError as err:
        assert "no_such_name" in str(err)
    else:
        raise AssertionError("expected AttributeError")
