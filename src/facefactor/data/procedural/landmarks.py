"""The procedural face's Multi-PIE 68 landmarks and its parts (regions), see
:mod:`facefactor.data.procedural`."""

from __future__ import annotations

import numpy as np

from facefactor.data.procedural._common import (_BROW_LANDMARKS, _V_EYE, _V_MOUTH)


class _Landmarks:
    """Methods of :class:`~facefactor.data.procedural.face.ProceduralFace` (a mixin)."""

    def _build_landmarks(self) -> None:
        nc, n_grid = self._nc, self._nr * self._nc
        u, v = self._u, self._v
        h = self._h0
        orig = np.arange(n_grid)

        def nearest(target_u, target_v, pool):
            d = (u[pool] - target_u) ** 2 + (v[pool] - target_v) ** 2
            return int(pool[np.argmin(d)])

        def mirror(k):
            return int(self.mirror_index[k])

        lm = np.zeros(68, dtype=np.int64)
        # Jaw line 0..16: equally spaced along the ring one vertex inside the boundary, from the
        # subject's right at eye height, round the chin, to the left.
        j_top = int(np.argmin(np.abs(self._v[orig.reshape(self._nr, nc)[:, 1]] - (_V_EYE + 3.0))))
        path = ([r * nc + 1 for r in range(j_top, 0, -1)]
                + [1 * nc + c for c in range(1, nc // 2 + 1)])
        pts = np.stack([u[path], v[path]], axis=1)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        for k in range(9):
            lm[k] = path[int(np.argmin(np.abs(arc - arc[-1] * k / 8.0)))]
        for k in range(9, 17):
            lm[k] = mirror(lm[16 - k])
        # Brows 17..21 (right, outer to inner), 22..26 mirrored.
        brow = [(-self._eye_u - du, _V_EYE + dv) for du, dv in _BROW_LANDMARKS]
        for k, (tu, tv) in enumerate(brow):
            lm[17 + k] = nearest(tu, tv, orig)
            lm[26 - k] = mirror(lm[17 + k])
        # Nose bridge 27..30 on the midline, tip at the highest point; base 31..35.
        mid = orig[(self._col[orig] == nc // 2)]
        tip_pool = mid[(v[mid] > -8) & (v[mid] < 8)]
        lm[30] = int(tip_pool[np.argmax(h[tip_pool])])
        lm[27] = nearest(0.0, 33.0, mid)
        for k, f in ((28, 1 / 3), (29, 2 / 3)):
            lm[k] = nearest(0.0, v[lm[27]] + f * (v[lm[30]] - v[lm[27]]), mid)
        lm[33] = nearest(0.0, -14.5, mid)
        lm[31] = nearest(-12.0, -11.0, orig)
        lm[32] = nearest(-6.0, -13.5, orig)
        lm[34], lm[35] = mirror(lm[32]), mirror(lm[31])
        # Eyes: corners are the slit ends, lids the slit vertices at 1/3 and 2/3.
        def slit_cols(name):
            row, c0, c1 = self._slits[name]
            return row, c0, c1

        def up_vertex(row, col):
            return row * nc + col

        def low_vertex(row, col):
            k = np.flatnonzero((self._grid_of == row * nc + col) & self._is_dup)
            return int(k[0]) if len(k) else row * nc + col

        row, c0, c1 = slit_cols("eye_R")            # c0 outer (more negative u), c1 inner
        span = c1 - c0
        lm[36], lm[39] = up_vertex(row, c0), up_vertex(row, c1)
        lm[37] = up_vertex(row, c0 + int(round(span / 3)))
        lm[38] = up_vertex(row, c0 + int(round(2 * span / 3)))
        lm[40] = low_vertex(row, c0 + int(round(2 * span / 3)))
        lm[41] = low_vertex(row, c0 + int(round(span / 3)))
        for a, b in ((42, 39), (43, 38), (44, 37), (45, 36), (46, 41), (47, 40)):
            lm[a] = mirror(lm[b])
        # Mouth: outer corners one column outside the slit ends, inner corners the ends.
        row, c0, c1 = slit_cols("mouth")
        lm[60], lm[64] = up_vertex(row, c0), up_vertex(row, c1)
        lm[48], lm[54] = up_vertex(row, c0 - 1), up_vertex(row, c1 + 1)
        vm = _V_MOUTH
        upper_pool = orig[v[orig] > vm + 1.0]
        lower_pool = orig[v[orig] < vm - 1.0]
        lm[49] = nearest(-16.0, vm + 6.5, upper_pool)
        lm[50] = nearest(-7.0, vm + 9.5, upper_pool)
        lm[51] = nearest(0.0, vm + 9.0, upper_pool[self._col[upper_pool] == nc // 2])
        lm[52], lm[53] = mirror(lm[50]), mirror(lm[49])
        lm[59] = nearest(-17.0, vm - 6.5, lower_pool)
        lm[58] = nearest(-8.0, vm - 9.5, lower_pool)
        lm[57] = nearest(0.0, vm - 10.0, lower_pool[self._col[lower_pool] == nc // 2])
        lm[56], lm[55] = mirror(lm[58]), mirror(lm[59])
        cols = np.arange(c0 + 1, c1)
        cu = u[row * nc + cols]
        c61 = cols[np.argmin(np.abs(cu + 10.0))]
        lm[61], lm[62], lm[63] = (up_vertex(row, c61), up_vertex(row, nc // 2),
                                  up_vertex(row, nc - 1 - c61))
        lm[65], lm[66], lm[67] = (low_vertex(row, nc - 1 - c61), low_vertex(row, nc // 2),
                                  low_vertex(row, c61))
        self.landmarks = lm

    def _build_regions(self) -> None:
        """Parts from landmark polygons in the unwrapped template plane (u, v) (arc lengths)."""
        lm = self.landmarks
        pts = np.stack([self._u, self._v], axis=1)

        def signed_distance(poly):
            q = np.stack([self._u[poly], self._v[poly]], axis=1)
            a = q
            b = np.roll(q, -1, axis=0)
            ab = b - a
            ap = pts[:, None, :] - a[None, :, :]
            t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
            d = np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1)
            # Even-odd rule.
            x, y = pts[:, 0, None], pts[:, 1, None]
            cond = (a[None, :, 1] > y) != (b[None, :, 1] > y)
            xint = a[None, :, 0] + (y - a[None, :, 1]) * ab[None, :, 0] / np.where(
                ab[None, :, 1] == 0, 1e-12, ab[None, :, 1])
            inside = (cond & (x < xint)).sum(axis=1) % 2 == 1
            return np.where(inside, -d, d)

        polys = {
            1: ([lm[[27, 35, 34, 33, 32, 31]]], 5.0),
            2: ([lm[[17, 18, 19, 20, 21, 39, 40, 41, 36]],
                 lm[[22, 23, 24, 25, 26, 45, 46, 47, 42]]], 5.0),
            3: ([lm[48:60]], 6.0),
        }
        score = np.full((len(pts), 4), np.inf)
        for label, (poly_list, margin) in polys.items():
            sd = np.min([signed_distance(p) for p in poly_list], axis=0)
            score[:, label] = np.where(sd < margin, sd - margin, np.inf)
        best = np.argmin(score, axis=1)
        best[~np.isfinite(score.min(axis=1))] = 0
        regions = np.concatenate([best, np.full(2 * self._n_cap, 2)]).astype(np.int16)
        self.regions = regions
