"""The README demo: built-in data, training, evaluation, renders."""

import json

from facefactor.cli.main import main


def test_demo_end_to_end(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--ids", "16", "--resolution", "24"]) == 0
    out = capsys.readouterr().out
    assert "| linear |" in out and "| bilinear |" in out
    assert (tmp_path / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((tmp_path / "run-linear" / "eval.json").read_text())
    assert doc["schema"] == "facefactor.eval/1" and doc["reconstruction"]["e_avd"]["mean"] > 0
