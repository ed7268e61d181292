"""Per-region E_avd and SCD."""

from __future__ import annotations

import math

import numpy as np
import pytest

from facefactor.metrics import (
    check_regions,
    face_regions,
    regional_mean,
    regional_surface_metrics,
    regional_vertex_distance,
)

NAMES = ["rest", "nose", "mouth"]


def _labels(v):
    lab = np.zeros(len(v), dtype=np.int16)
    lab[v[:, 0] >= 3] = 1
    lab[(v[:, 0] < 2) & (v[:, 1] >= 3)] = 2
    return lab


def test_offset_in_one_region(grid_mesh):
    v, _ = grid_mesh
    lab = _labels(v)
    p = v.copy()
    p[lab == 1] += [0.0, 3.0, 4.0]
    r = regional_vertex_distance(p, v, lab, NAMES)
    assert r == {"rest": 0.0, "nose": 5.0, "mouth": 0.0}
    rb = regional_vertex_distance(np.stack([p, v]), np.stack([v, v]), lab, NAMES)
    assert rb["nose"].tolist() == [5.0, 0.0]


def test_against_naive_loop(grid_mesh, rng):
    v, _ = grid_mesh
    lab = _labels(v)
    p = v + rng.standard_normal(v.shape)
    r = regional_vertex_distance(p, v, lab, NAMES)
    for k, name in enumerate(NAMES):
        idx = [i for i in range(len(v)) if lab[i] == k]
        assert r[name] == pytest.approx(sum(math.dist(p[i], v[i]) for i in idx) / len(idx), rel=1e-12)


def test_regional_mean_with_mask():
    lab = np.array([0, 0, 1, 1])
    x = np.array([1.0, 3.0, 5.0, 7.0])
    assert regional_mean(x, lab, ["a", "b"], mask=np.array([True, False, True, True])) == {"a": 1.0, "b": 6.0}
    with pytest.raises(ValueError, match="no vertex left"):
        regional_mean(x, lab, ["a", "b"], mask=np.array([False, False, True, True]))


def test_face_regions_majority():
    lab = np.array([0, 0, 1, 2, 1])
    faces = np.array([[0, 1, 2], [2, 4, 0], [2, 3, 1], [3, 2, 4], [0, 2, 3]])
    # [0,0,1] -> 0; [1,1,0] -> 1; [1,2,0] three-way -> first (1); [2,1,1] -> 1; [0,1,2] -> 0
    assert face_regions(faces, lab).tolist() == [0, 1, 1, 1, 0]


def test_regional_surface_metrics(grid_mesh):
    v, f = grid_mesh
    lab = _labels(v)
    same = regional_surface_metrics(v, f, lab, v, f, lab, NAMES, n=500)
    assert all(same[n].scd == 0.0 for n in NAMES)
    # lift the nose region's vertices by 0.25: rest far from it barely changes, nose SCD ~ 2 h
    p = v.copy()
    p[lab == 1, 2] += 0.25
    r = regional_surface_metrics(p, f, lab, v, f, lab, NAMES, n=4000)
    assert r["nose"].scd > 0.4
    assert r["mouth"].scd == 0.0


def test_bad_regions(grid_mesh):
    v, f = grid_mesh
    lab = _labels(v)
    with pytest.raises(ValueError, match="only 2 names"):
        check_regions(lab, NAMES[:2], len(v))
    with pytest.raises(ValueError, match="'eyes' \\(label 3\\) has no vertices"):
        check_regions(lab, NAMES + ["eyes"], len(v))
    with pytest.raises(ValueError, match=r"expected shape \(30,\)"):
        regional_vertex_distance(v, v, lab[:-1], NAMES)
    with pytest.raises(TypeError, match="integer labels"):
        check_regions(lab.astype(float), NAMES, len(v))
