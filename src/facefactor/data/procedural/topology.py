"""The procedural face's grid, openings, depth field and wrap (construction steps 1-4 of
:mod:`facefactor.data.procedural`) and the identity fields."""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import PchipInterpolator

from facefactor.data.procedural._common import (_CHIN_LIFT, _CHIN_LIFT_RANGE, _COL_DENSITY, _EYE_INNER,
                                                _EYE_OPEN_DOWN, _EYE_OPEN_UP, _EYE_OUTER, _LIP_GAP,
                                                _MOUTH_CORNER, NAMED_IDENTITY_PARAMETERS, _NOSE_D, _NOSE_V,
                                                _NOSE_W, _OUTLINE, _RADIUS_CHIN, _RADIUS_TOP, _RANDOM_SD,
                                                _smoothstep, _V_BOTTOM, _V_EYE, _V_MOUTH, _V_TOP)


class _Topology:
    """Methods of :class:`~facefactor.data.procedural.face.ProceduralFace` (a mixin)."""

    def _build_topology(self) -> None:
        nc = 2 * (self.resolution // 2) + 1
        nr = int(round(1.1 * self.resolution))
        self._nc, self._nr = nc, nr
        # Rows: piecewise uniform in v so that two rows lie exactly on the eye and mouth lines;
        # the band between mouth and eyes is 1.25x denser.
        lb, lf, lt = _V_MOUTH - _V_BOTTOM, _V_EYE - _V_MOUTH, _V_TOP - _V_EYE
        n_int = nr - 1
        nb = max(2, int(round(n_int * lb / (lb + 1.25 * lf + lt))))
        nt = max(2, int(round(n_int * lt / (lb + 1.25 * lf + lt))))
        nf = n_int - nb - nt
        rows = np.concatenate([np.linspace(_V_BOTTOM, _V_MOUTH, nb + 1)[:-1],
                               np.linspace(_V_MOUTH, _V_EYE, nf + 1)[:-1],
                               np.linspace(_V_EYE, _V_TOP, nt + 1)])
        self._row_mouth, self._row_eye = nb, nb + nf
        t = np.linspace(-1.0, 1.0, nr)
        s = np.linspace(-1.0, 1.0, nc)
        ss, rr = np.meshgrid(s, rows)           # (nr, nc)
        _, tt = np.meshgrid(s, t)
        outline = PchipInterpolator(_OUTLINE[:, 0], _OUTLINE[:, 1])
        # Column mapping g(s) (u = U(v) g(s)): the cubic (s + 0.6 s^3) / 1.6 (denser in the
        # middle), then bent through the nearest columns so that the eye corners (on the eye row)
        # and mouth corners (on the mouth row) lie exactly at their target arc lengths.
        g0 = (s + _COL_DENSITY * s ** 3) / (1.0 + _COL_DENSITY)
        knots = {0.0: 0.0, 1.0: 1.0}
        targets = ((_EYE_INNER, _V_EYE), (_EYE_OUTER, _V_EYE), (_MOUTH_CORNER, _V_MOUTH))
        for target, row_v in targets:
            want = target / float(outline(row_v))
            col = int(np.argmin(np.abs(g0 - want)))
            if 0.0 < s[col] < 1.0 and s[col] not in knots:
                knots[float(s[col])] = want
        ks = np.array(sorted(knots))
        kg = np.array([knots[k] for k in ks])
        if np.any(np.diff(kg) <= 0):
            raise ValueError(
                f"resolution {self.resolution} too coarse for the eye and mouth layout")
        bend = PchipInterpolator(np.concatenate([-ks[:0:-1], ks]), np.concatenate([-kg[:0:-1], kg]))
        g = bend(ss)
        u = outline(rr) * g
        lift = _CHIN_LIFT * ss ** 2 * np.clip(1.0 - (rr - _V_BOTTOM) / _CHIN_LIFT_RANGE, 0, 1) ** 2
        v = rr + lift
        n_grid = nr * nc
        grid_s, grid_t = ss.reshape(-1), tt.reshape(-1)
        grid_u, grid_v = u.reshape(-1), v.reshape(-1)

        def nearest_col(row: int, target: float) -> int:
            return int(np.argmin(np.abs(u[row] - target)))

        je, jm = self._row_eye, self._row_mouth
        r_out, r_in = nearest_col(je, -_EYE_OUTER), nearest_col(je, -_EYE_INNER)
        m_c = nearest_col(jm, -_MOUTH_CORNER)
        mid = nc // 2
        if not (1 <= r_out < r_in - 2 and r_in < mid - 1 and 1 <= m_c < mid - 2):
            raise ValueError(f"resolution {self.resolution} too coarse for the eye and mouth slits")
        # Slits: (row, first corner column, last corner column); interior columns are cut.
        self._slits = {
            "eye_R": (je, r_out, r_in),
            "eye_L": (je, nc - 1 - r_in, nc - 1 - r_out),
            "mouth": (jm, m_c, nc - 1 - m_c),
        }
        idx_up = np.arange(n_grid).reshape(nr, nc)
        idx_low = idx_up.copy()
        dup_src = []
        for name in ("eye_R", "eye_L", "mouth"):
            row, c0, c1 = self._slits[name]
            for col in range(c0 + 1, c1):
                idx_low[row, col] = n_grid + len(dup_src)
                dup_src.append(row * nc + col)
        dup_src = np.array(dup_src, dtype=np.int64)
        self.n_surface = n_grid + len(dup_src)
        self._dup_src = dup_src
        self._is_dup = np.zeros(self.n_surface, dtype=bool)
        self._is_dup[n_grid:] = True
        src = np.concatenate([np.arange(n_grid), dup_src])
        self._grid_of = src                      # grid vertex each surface vertex comes from
        self._col = src % nc
        self._row = src // nc
        self._s = grid_s[src]
        self._t = grid_t[src]
        u_all = grid_u[src].copy()
        v_all = grid_v[src].copy()
        # Faces: quads split with mirror-symmetric diagonals; the top corners of a quad take the
        # lower-sheet (duplicate) vertex of a slit, the bottom corners the upper-sheet original.
        jj, ii = np.meshgrid(np.arange(nr - 1), np.arange(nc - 1), indexing="ij")
        a = idx_up[jj, ii]
        b = idx_up[jj, ii + 1]
        c = idx_low[jj + 1, ii + 1]
        d = idx_low[jj + 1, ii]
        # Diagonal of each quad: the one giving the better worst triangle (quality 4 sqrt(3) area
        # over the sum of squared edges, in the canonical plane) on the left half, mirrored on
        # the right half so that the mesh is mirror-symmetric.
        pu, pv = grid_u.reshape(nr, nc), grid_v.reshape(nr, nc)
        corner = [(pu[jj, ii], pv[jj, ii]), (pu[jj, ii + 1], pv[jj, ii + 1]),
                  (pu[jj + 1, ii + 1], pv[jj + 1, ii + 1]), (pu[jj + 1, ii], pv[jj + 1, ii])]

        def quality(i0, i1, i2):
            (x0, y0), (x1, y1), (x2, y2) = corner[i0], corner[i1], corner[i2]
            area = 0.5 * ((x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0))
            edges = (x1 - x0) ** 2 + (y1 - y0) ** 2 + (x2 - x1) ** 2 + (y2 - y1) ** 2 \
                + (x0 - x2) ** 2 + (y0 - y2) ** 2
            return 4.0 * math.sqrt(3.0) * area / edges

        q_ac = np.minimum(quality(0, 1, 2), quality(0, 2, 3))
        q_bd = np.minimum(quality(0, 1, 3), quality(1, 2, 3))
        use_ac = q_ac >= q_bd
        right = ii >= mid
        use_ac[right] = ~use_ac[:, ::-1][right]
        t1 = np.where(use_ac[..., None], np.stack([a, b, c], -1), np.stack([a, b, d], -1))
        t2 = np.where(use_ac[..., None], np.stack([a, c, d], -1), np.stack([b, c, d], -1))
        surf_faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])
        self._surf_faces = surf_faces.astype(np.int64)
        # Open the slits in the canonical plane: eyes to an almond, the mouth by a thin gap.
        for name, up_amp, low_amp, sig_up, sig_low, power in (
                ("eye_R", _EYE_OPEN_UP, _EYE_OPEN_DOWN, 5.0, 5.0, 0.7),
                ("eye_L", _EYE_OPEN_UP, _EYE_OPEN_DOWN, 5.0, 5.0, 0.7),
                ("mouth", _LIP_GAP / 2, _LIP_GAP / 2, 1.5, 1.5, 1.0)):
            row, c0, c1 = self._slits[name]
            u0, u1 = grid_u[row * nc + c0], grid_u[row * nc + c1]
            half = (u1 - u0) / 2.0
            xi = (u_all - (u0 + u1) / 2.0) / half
            shape = np.clip(1.0 - xi ** 2, 0.0, None) ** power
            vrow = rows[row]
            is_above = (self._row > row) | ((self._row == row) & ~self._is_dup)
            dv_up = up_amp * shape * np.exp(-0.5 * ((v_all - vrow) / sig_up) ** 2)
            dv_low = -low_amp * shape * np.exp(-0.5 * ((v_all - vrow) / sig_low) ** 2)
            v_all = v_all + np.where(is_above, dv_up, dv_low)
        self._u, self._v = u_all, v_all
        # Feature centres of the canonical layout.
        row, c0, c1 = self._slits["eye_L"]
        self._eye_u = (grid_u[row * nc + c0] + grid_u[row * nc + c1]) / 2.0
        self._eye_half = (grid_u[row * nc + c1] - grid_u[row * nc + c0]) / 2.0
        row, c0, c1 = self._slits["mouth"]
        self._mouth_u = grid_u[row * nc + c1]
        # Eyeball caps: a centre vertex and rings of sectors on the front of an ellipsoid.
        nk = max(4, int(round(self.resolution / 6)))
        ns = max(10, int(round(2.5 * nk)))
        self._cap_theta = np.concatenate([[0.0], np.repeat(np.radians(115.0) * np.arange(1, nk + 1)
                                                           / nk, ns)])
        self._cap_psi = np.concatenate([[0.0], np.tile(2 * np.pi * np.arange(ns) / ns, nk)])
        self._n_cap = 1 + nk * ns
        tris = []
        for m in range(ns):
            tris.append((0, 1 + m, 1 + (m + 1) % ns))
        for k in range(nk - 1):
            for m in range(ns):
                p0 = 1 + k * ns + m
                p1 = 1 + k * ns + (m + 1) % ns
                q0 = p0 + ns
                q1 = p1 + ns
                tris.append((p0, q0, q1))
                tris.append((p0, q1, p1))
        cap = np.array(tris, dtype=np.int64)
        # The left eye's frame (lateral, up, forward) is right-handed, the right eye's is mirrored.
        off_r = self.n_surface
        off_l = self.n_surface + self._n_cap
        self.faces = np.concatenate([self._surf_faces, cap[:, ::-1] + off_r, cap + off_l])
        # Mirror map.
        mirror_grid = (self._row * nc + (nc - 1 - self._col))
        mirror = np.empty(self.n_surface, dtype=np.int64)
        mirror[: n_grid] = mirror_grid[: n_grid]
        lookup = {(int(r), int(cc)): k for k, (r, cc) in enumerate(zip(self._row[n_grid:],
                                                                       self._col[n_grid:]))}
        for k in range(len(dup_src)):
            r, cc = int(self._row[n_grid + k]), int(self._col[n_grid + k])
            mirror[n_grid + k] = n_grid + lookup[(r, nc - 1 - cc)]
        caps = np.arange(self._n_cap)
        self.mirror_index = np.concatenate([mirror, caps + off_l, caps + off_r])
        # Sparse vertex-face incidence for normals of the surface.
        fs = self._surf_faces
        rows_i = fs.reshape(-1)
        cols_i = np.repeat(np.arange(len(fs)), 3)
        self._vf = sp.csr_matrix((np.ones(len(rows_i)), (rows_i, cols_i)),
                                 shape=(self.n_surface, len(fs)))

    def _gauss(self, cu, cv, su, sv):
        return np.exp(-0.5 * ((self._u - cu) / su) ** 2 - 0.5 * ((self._v - cv) / sv) ** 2)

    def _bump(self, cu, cv, su, sv):
        """Compact Gaussian-like falloff (1 - r^2 / 9)^4 for r = |((u - cu) / su, (v - cv) / sv)|
        < 3 (0 beyond): within 0.04 of exp(-r^2 / 2), C2 and zero outside three sigmas."""
        r2 = ((self._u - cu) / su) ** 2 + ((self._v - cv) / sv) ** 2
        return np.clip(1.0 - r2 / 9.0, 0.0, None) ** 4

    def _gauss_lr(self, cu, cv, su, sv):
        """Sum of a Gaussian bump and its mirror image (cu and -cu)."""
        return self._gauss(cu, cv, su, sv) + self._gauss(-cu, cv, su, sv)

    def _template_depth(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        u, v = self._u, self._v
        au = np.abs(u)
        parts: dict[str, np.ndarray] = {}
        # Midline profile: forehead slopes back above the brows, the chin curves under.
        prof = -0.012 * np.clip(v - 45.0, 0, None) ** 2 - 0.02 * np.clip(-62.0 - v, 0, None) ** 2
        parts["profile"] = prof
        # Brow ridge: an arched band over each eye, and the glabella between.
        ue = self._eye_u
        vb = 49.0 + 5.0 * np.clip(1.0 - ((au - ue - 2.0) / 28.0) ** 2, 0, None)
        band = np.exp(-0.5 * ((v - vb) / 5.0) ** 2) * np.exp(-0.5 * ((au - ue) / 21.0) ** 2)
        parts["brow"] = 3.0 * band + 2.0 * self._gauss(0.0, 47.0, 10.0, 6.0)
        # Eye sockets and the upper-lid crease.
        parts["sockets"] = (-7.0 * self._gauss_lr(self._eye_u, _V_EYE, 13.0, 10.0)
                            - 1.5 * self._gauss_lr(self._eye_u, _V_EYE + 9.0, 10.0, 2.5))
        # Nose: a ridge of height D(v) and half width W(v) with a rounded cross-section; alae.
        d_of = PchipInterpolator(_NOSE_V[::-1], _NOSE_D[::-1], extrapolate=False)
        w_of = PchipInterpolator(_NOSE_V[::-1], _NOSE_W[::-1], extrapolate=True)
        dv = np.nan_to_num(d_of(np.clip(v, _NOSE_V[-1], _NOSE_V[0])), nan=0.0)
        r = u / w_of(np.clip(v, _NOSE_V[-1], _NOSE_V[0]))
        nose = dv * np.exp(-np.abs(r) ** 2.4 / 1.2)
        alae = 5.5 * self._gauss_lr(11.5, -9.0, 4.5, 4.0)
        alar_groove = -1.2 * (np.exp(-0.5 * ((np.hypot((au - 11.5) / 7.0, (v + 9.0) / 6.0) - 1.0)
                                             / 0.18) ** 2))
        parts["nose"] = nose
        parts["alae"] = alae + alar_groove
        # Lower face: muzzle (dental arch), lips, contact groove, philtrum, chin, corners.
        vm = _V_MOUTH
        parts["muzzle"] = 14.0 * self._gauss(0.0, vm + 5.0, 26.0, 22.0)
        # Lips: the vermilion of each lip is a bump across the lip whose height shrinks towards
        # the corners as sqrt(1 - (u / corner)^2); a thin ridge marks the upper lip's border.
        ru = np.clip(1.0 - (u / (self._mouth_u + 2.0)) ** 2, 0.0, None)
        hu = 1.0 + 8.0 * np.sqrt(ru) * (1.0 - 0.12 * np.exp(-0.5 * (u / 3.0) ** 2))
        hl = 1.0 + 9.5 * np.sqrt(ru)
        xu = (v - vm) / hu
        xl = (vm - v) / hl
        upper = (2.6 * np.exp(-0.5 * ((xu - 0.55) / 0.32) ** 2)
                 + 0.7 * np.exp(-0.5 * ((xu - 1.0) / 0.12) ** 2)) * ru ** 0.5
        lower = 3.8 * np.exp(-0.5 * ((xl - 0.5) / 0.36) ** 2) * ru ** 0.5
        contact = -1.6 * np.exp(-0.5 * ((v - vm) / 1.3) ** 2) * ru ** 0.25
        parts["lips"] = upper + lower
        parts["lip_detail"] = contact
        philtrum = (-0.9 * np.exp(-0.5 * (u / 2.5) ** 2)
                    * np.exp(-0.5 * ((v - (vm + 14.0)) / 4.0) ** 2))
        sulcus = -2.5 * self._gauss(0.0, vm - 15.0, 16.0, 4.0)
        chin = 6.0 * self._gauss(0.0, -64.0, 15.0, 9.0)
        corners = -1.5 * self._gauss_lr(self._mouth_u + 0.5, vm, 3.5, 3.0)
        parts["mouth_detail"] = philtrum + sulcus + corners
        parts["chin"] = chin
        parts["cheeks"] = 3.5 * self._gauss_lr(47.0, 10.0, 18.0, 13.0)
        parts["temples"] = -3.0 * self._gauss_lr(70.0, 45.0, 12.0, 14.0)
        h = np.zeros_like(u)
        for value in parts.values():
            h = h + value
        return h, parts

    def _build_fields(self) -> None:
        """Template depth and the linear identity fields (du, dv, dh per unit coefficient)."""
        u, v, s = self._u, self._v, self._s
        h0, parts = self._template_depth()
        self._h0 = h0
        vm, ve, ue = _V_MOUTH, _V_EYE, self._eye_u
        n = self.n_surface
        k_named = len(NAMED_IDENTITY_PARAMETERS)
        du = np.zeros((n, k_named + self.n_random))
        dv = np.zeros_like(du)
        dh = np.zeros_like(du)
        col = {name: k for k, name in enumerate(NAMED_IDENTITY_PARAMETERS)}
        sign = np.sign(u)
        eye_blob = self._gauss_lr(ue, ve, 16.0, 13.0)
        du[:, col["face_width"]] = 0.05 * u * (0.35 + 0.65 * s ** 2)
        dv[:, col["face_height"]] = 0.04 * v
        low = _smoothstep((vm + 20.0 - v) / 45.0)
        du[:, col["jaw_width"]] = 0.07 * u * s ** 2 * low
        dh[:, col["chin"]] = 4.0 * self._gauss(0.0, -64.0, 17.0, 10.0)
        dv[:, col["chin"]] = -2.0 * _smoothstep((vm - 8.0 - v) / 25.0)
        dh[:, col["cheeks"]] = 3.0 * self._gauss_lr(46.0, 5.0, 18.0, 15.0)
        dh[:, col["brow_ridge"]] = 2.5 * parts["brow"] / 3.0
        du[:, col["eye_spacing"]] = 1.8 * sign * eye_blob
        side_u = u - sign * ue
        eye_local = self._gauss_lr(ue, ve, 15.0, 11.0)
        du[:, col["eye_size"]] = 0.08 * side_u * eye_local
        dv[:, col["eye_size"]] = 0.08 * (v - ve) * eye_local
        dv[:, col["eye_height"]] = 2.5 * np.exp(-0.5 * ((v - (ve + 8.0)) / 16.0) ** 2)
        n_len = (_smoothstep((33.0 - v) / 28.0)
                 * np.exp(-0.5 * (np.clip(-16.0 - v, 0, None) / 9.0) ** 2)
                 * np.exp(-0.5 * (u / 24.0) ** 2))
        dv[:, col["nose_length"]] = -2.5 * n_len
        du[:, col["nose_width"]] = 0.11 * u * self._gauss(0.0, -6.0, 20.0, 14.0)
        dh[:, col["nose_projection"]] = (3.0 / _NOSE_D.max()) * parts["nose"] + 0.3 * parts["alae"]
        dh[:, col["nose_bridge"]] = 2.0 * np.exp(-0.5 * (u / 7.0) ** 2) * np.exp(
            -0.5 * ((v - 20.0) / 9.0) ** 2)
        du[:, col["mouth_width"]] = 0.09 * u * self._gauss(0.0, vm, 30.0, 14.0)
        dv[:, col["mouth_height"]] = 2.5 * self._gauss(0.0, vm, 40.0, 16.0)
        lips_blob = self._gauss(0.0, vm, self._mouth_u * 0.9, 10.0)
        dv[:, col["lip_thickness"]] = 0.18 * (v - vm) * lips_blob
        dh[:, col["lip_thickness"]] = 1.2 * parts["lips"] / 3.8
        # Random smooth fields: orthonormalised seeded combinations of low cosine modes of the
        # grid parameters (s, t), applied as depth (mm); the same on both sheets of a slit.
        if self.n_random:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x6661636520]))
            modes = []
            for a in range(5):
                for b in range(5):
                    if a == 0 and b == 0:
                        continue
                    modes.append(np.cos(np.pi * a * (self._s + 1) / 2)
                                 * np.cos(np.pi * b * (self._t + 1) / 2) / (1.0 + a * a + b * b))
            window = 0.15 + 0.85 * (1.0 - self._s ** 2) * (1.0 - self._t ** 2)
            modes = np.stack(modes, axis=1) * window[:, None]  # (n, 24)
            coef = rng.standard_normal((modes.shape[1], self.n_random))
            fields = modes @ coef
            q, _ = np.linalg.qr(fields)
            q = q * math.sqrt(n)                            # unit RMS per field
            dh[:, k_named:] = _RANDOM_SD * q
        self._du, self._dv, self._dh = du, dv, dh
        # Radius of the base cylinder at each vertex (from the template height).
        self._radius = _RADIUS_CHIN + (_RADIUS_TOP - _RADIUS_CHIN) * _smoothstep(
            (self._v - _V_BOTTOM) / 80.0)
        self._duT = np.ascontiguousarray(du.T)
        self._dvT = np.ascontiguousarray(dv.T)
        self._dhT = np.ascontiguousarray(dh.T)
