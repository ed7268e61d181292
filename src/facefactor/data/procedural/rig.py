"""The procedural face's expression rig: jaw skinning, eyelids, the displacement terms and how
they are applied (the Expressions section of :mod:`facefactor.data.procedural`)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from facefactor.data.procedural._common import (_dot3, _EXP, _Eye, _FALLOFF_CUT, _JAW_ANGLE, _JAW_SIDE_ANGLE,
                                                _rotate_about, _smoothstep, _V_EYE, _V_MOUTH)


class _Rig:
    """Methods of :class:`~facefactor.data.procedural.face.ProceduralFace` (a mixin)."""

    def _build_jaw_weights(self) -> None:
        """Harmonic interpolation on the template graph, then a smoothstep (C1 at constraints)."""
        n = self.n_surface
        f = self._surf_faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        adj = (adj + adj.T).tocsr()
        lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
        vm = _V_MOUTH
        fixed = np.zeros(n, dtype=bool)
        value = np.zeros(n)
        lateral = np.clip(np.abs(self._u) - 28.0, 0.0, None)
        below = self._v < vm - 13.0 - 0.3 * lateral
        above = self._v > vm + 9.0 + 0.4 * lateral
        fixed |= below | above
        value[below] = 1.0
        row, c0, c1 = self._slits["mouth"]
        on_slit = (self._row == row) & (self._col > c0) & (self._col < c1)
        xi = self._u / self._mouth_u
        open_shape = np.sqrt(np.clip(1.0 - xi ** 2, 0.0, None))
        lower_sheet = on_slit & self._is_dup
        upper_sheet = on_slit & ~self._is_dup
        fixed |= on_slit
        value[lower_sheet] = 0.5 + 0.5 * open_shape[lower_sheet]
        value[upper_sheet] = 0.5 - 0.5 * open_shape[upper_sheet]
        def harmonic(lap, fixed, value):
            free = ~fixed
            w = value.copy()
            w[free] = spla.spsolve(lap[free][:, free].tocsc(), -lap[free][:, fixed] @ value[fixed])
            return _smoothstep(w)

        self._w_jaw = harmonic(lap, fixed, value)
        # Sideways and forward jaw motion carry both lips alike: the same solve on the graph
        # with the mouth slit sewn shut (each lower-sheet vertex joined to its original).
        dups = np.flatnonzero(self._is_dup)
        sew = sp.coo_matrix((np.ones(len(dups)), (dups, self._grid_of[dups])), shape=(n, n))
        adj_sewn = (adj + sew + sew.T).tocsr()
        lap_sewn = sp.diags(np.asarray(adj_sewn.sum(axis=1)).ravel()) - adj_sewn
        self._w_jaw_side = harmonic(lap_sewn, below | above, np.where(below, 1.0, 0.0))
        self.jaw_weights = np.concatenate([self._w_jaw, np.zeros(2 * self._n_cap)])

    def _build_lids(self) -> None:
        """Eyelid skinning: which vertices rotate with the upper / lower lid, and how much."""
        nc = self._nc
        self._lids = {}
        for name in ("eye_R", "eye_L"):
            row, c0, c1 = self._slits[name]
            cols = np.arange(c0, c1 + 1)
            upper_margin = row * nc + cols
            lower_margin = np.array([
                int(np.flatnonzero((self._grid_of == row * nc + c) & self._is_dup)[0])
                if c0 < c < c1 else row * nc + c for c in cols])
            u_cols = self._u[upper_margin]
            side = 1.0 if name == "eye_L" else -1.0
            center = side * self._eye_u
            xi_cols = (u_cols - center) / self._eye_half
            xi = (self._u - center) / self._eye_half
            inside = np.abs(xi) < 1.0
            above = (self._row > row) | ((self._row == row) & ~self._is_dup)
            v_up = np.interp(xi, xi_cols, self._v[upper_margin])
            v_low = np.interp(xi, xi_cols, self._v[lower_margin])
            # Upper lid: weight 1 at the margin falling to 0 at 9 mm above it; lower lid: 7 mm.
            w_up = np.where(inside & above, 1.0 - _smoothstep((self._v - v_up) / 9.0), 0.0)
            w_low = np.where(inside & ~above, 1.0 - _smoothstep((v_low - self._v) / 7.0), 0.0)
            sel_up = np.flatnonzero(w_up > 1e-9)
            sel_low = np.flatnonzero(w_low > 1e-9)
            # Interpolation matrix from per-column opening angles to every lid vertex.
            def interp_matrix(sel):
                x = xi[sel]
                order = np.argsort(xi_cols)
                xs = xi_cols[order]
                m = np.zeros((len(sel), len(cols)))
                pos = np.clip(np.searchsorted(xs, x) - 1, 0, len(xs) - 2)
                t = np.clip((x - xs[pos]) / (xs[pos + 1] - xs[pos]), 0.0, 1.0)
                m[np.arange(len(sel)), order[pos]] = 1.0 - t
                m[np.arange(len(sel)), order[pos + 1]] += t
                return m
            support = np.flatnonzero(np.hypot(self._u - center, self._v - _V_EYE) < 30.0)
            self._lids[name] = dict(
                upper_margin=upper_margin, lower_margin=lower_margin,
                sel_up=sel_up, w_up=w_up[sel_up], m_up=interp_matrix(sel_up),
                sel_low=sel_low, w_low=w_low[sel_low], m_low=interp_matrix(sel_low),
                support=support)

    def _build_expression_terms(self) -> None:
        """Displacement terms: (expression, kind, template falloff (n,), amplitude function).

        kinds: "tangent" (world vector projected on the tangent plane of the identity's neutral),
        "normal" (scalar along its vertex normal), "world" (world vector), "scale" (diagonal
        3-vector k: displacement k * (p - centre) with an identity-dependent centre).
        """
        G = self._bump
        vm = _V_MOUTH
        uc, ue = self._mouth_u, self._eye_u
        wj = self._w_jaw
        up_lip, low_lip = 1.0 - wj, wj
        terms = []

        def add(name, kind, falloff, amp, center=None):
            falloff = np.asarray(falloff, dtype=np.float64)
            support = np.flatnonzero(falloff > _FALLOFF_CUT)
            terms.append((_EXP[name], kind, support, falloff[support], amp, center))

        def v3(F, x, y, z):
            return np.stack(np.broadcast_arrays(x, y, z), axis=-1)

        for side, sfx in ((1.0, "_L"), (-1.0, "_R")):
            k = 1 if side > 0 else 0
            # Brows (scaled by the brow-to-eye distance Dbe and eye width We of that side).
            add("browDown" + sfx, "tangent", G(side * ue, 53.0, 16.0, 8.0),
                lambda F, s=side, k=k: v3(F, -s * 0.10 * F.We[:, k], -0.22 * F.Dbe[:, k], 0.0))
            add("browDown" + sfx, "tangent", G(side * (ue - 19.0), 48.0, 7.0, 7.0),
                lambda F, s=side, k=k: v3(F, -s * 0.05 * F.We[:, k], -0.18 * F.Dbe[:, k], 0.0))
            add("browDown" + sfx, "normal", G(side * 24.0, 52.0, 14.0, 7.0),
                lambda F, k=k: 0.05 * F.Dbe[:, k])
            add("browInnerUp" + sfx, "tangent", G(side * (ue - 16.0), 52.0, 9.0, 10.0),
                lambda F, s=side, k=k: v3(F, s * 0.02 * F.We[:, k], 0.28 * F.Dbe[:, k], 0.0))
            add("browInnerUp" + sfx, "tangent", G(side * (ue - 20.0), 63.0, 12.0, 10.0),
                lambda F, k=k: v3(F, 0.0, 0.12 * F.Dbe[:, k], 0.0))
            add("browOuterUp" + sfx, "tangent", G(side * (ue + 15.0), 52.0, 12.0, 10.0),
                lambda F, s=side, k=k: v3(F, s * 0.03 * F.We[:, k], 0.26 * F.Dbe[:, k], 0.0))
            # Cheeks.
            add("cheekPuff" + sfx, "normal", G(side * 42.0, -24.0, 17.0, 16.0),
                lambda F: 0.065 * F.Fw)
            add("cheekPuff" + sfx, "tangent", G(side * uc, vm, 6.0, 6.0),
                lambda F, s=side: v3(F, s * 0.04 * F.Wm, 0.0, 0.0))
            add("cheekSquint" + sfx, "tangent", G(side * (ue + 6.0), 12.0, 14.0, 9.0),
                lambda F, k=k: v3(F, 0.0, 0.16 * F.We[:, k], 0.0))
            add("cheekSquint" + sfx, "normal", G(side * (ue + 6.0), 12.0, 14.0, 9.0),
                lambda F, k=k: 0.06 * F.We[:, k])
            add("eyeSquint" + sfx, "tangent", G(side * (ue + 2.0), 18.0, 11.0, 6.0),
                lambda F, k=k: v3(F, 0.0, 0.06 * F.We[:, k], 0.0))
            # Mouth corners (scaled by the mouth width Wm).
            corner = G(side * uc, vm, 0.42 * uc, 0.46 * uc)
            add("mouthSmile" + sfx, "world", corner,
                lambda F, s=side: v3(F, s * 0.14 * F.Wm, 0.15 * F.Wm, 0.0))
            add("mouthSmile" + sfx, "world", corner,
                lambda F: v3(F, 0.0, 0.0, -0.05 * F.Wm))
            add("mouthSmile" + sfx, "normal", G(side * (uc + 12.0), vm + 16.0, 14.0, 12.0),
                lambda F: 0.07 * F.Wm)
            add("mouthSmile" + sfx, "world", G(side * (uc + 12.0), vm + 16.0, 14.0, 12.0),
                lambda F: v3(F, 0.0, 0.06 * F.Wm, 0.0))
            add("mouthFrown" + sfx, "world", G(side * uc, vm, 9.0, 9.0),
                lambda F, s=side: v3(F, s * 0.03 * F.Wm, -0.13 * F.Wm, 0.0))
            add("mouthFrown" + sfx, "world", G(side * (uc + 4.0), vm - 12.0, 10.0, 10.0),
                lambda F, s=side: v3(F, s * 0.02 * F.Wm, -0.06 * F.Wm, 0.0))
            add("mouthDimple" + sfx, "world", G(side * uc, vm, 7.0, 7.0),
                lambda F, s=side: v3(F, s * 0.06 * F.Wm, 0.01 * F.Wm, 0.0))
            add("mouthDimple" + sfx, "world", G(side * uc, vm, 7.0, 7.0),
                lambda F: v3(F, 0.0, 0.0, -0.05 * F.Wm))
            add("mouthDimple" + sfx, "normal", G(side * (uc + 9.0), vm + 1.0, 4.0, 4.0),
                lambda F: -0.03 * F.Wm)
            add("mouthStretch" + sfx, "world", G(side * uc, vm, 10.0, 10.0),
                lambda F, s=side: v3(F, s * 0.13 * F.Wm, -0.07 * F.Wm, 0.0))
            add("mouthStretch" + sfx, "world", G(side * uc, vm, 10.0, 10.0),
                lambda F: v3(F, 0.0, 0.0, -0.03 * F.Wm))
            add("mouthStretch" + sfx, "world", low_lip * G(side * 0.4 * uc, vm - 4.0, 12.0, 8.0),
                lambda F: v3(F, 0.0, -0.05 * F.Wm, 0.0))
            lowside = low_lip * G(side * 0.44 * uc, vm - 4.0, 0.56 * uc, 8.0)
            add("mouthLowerDown" + sfx, "world", lowside,
                lambda F: v3(F, 0.0, -0.12 * F.Wm, 0.0))
            add("mouthLowerDown" + sfx, "world", lowside,
                lambda F: v3(F, 0.0, 0.0, 0.02 * F.Wm))
            upside = up_lip * G(side * 0.44 * uc, vm + 4.0, 0.56 * uc, 9.0)
            add("mouthUpperUp" + sfx, "world", upside,
                lambda F: v3(F, 0.0, 0.11 * F.Wm, 0.0))
            add("mouthUpperUp" + sfx, "world", upside,
                lambda F: v3(F, 0.0, 0.0, 0.02 * F.Wm))
            add("mouthUpperUp" + sfx, "world", G(side * 20.0, -12.0, 8.0, 8.0),
                lambda F: v3(F, 0.0, 0.04 * F.Wm, 0.0))
            press = G(side * 0.5 * uc, vm, 0.6 * uc, 8.0)
            add("mouthPress" + sfx, "scale", press, lambda F: v3(F, 0.0, -0.35, 0.0),
                lambda F, k=k: F.lip_side[:, k])
            add("mouthPress" + sfx, "world", press, lambda F: v3(F, 0.0, 0.0, -0.03 * F.Wm))
            # Nose.
            add("noseSneer" + sfx, "world", G(side * 12.0, -6.0, 7.0, 9.0),
                lambda F: v3(F, 0.0, 0.12 * F.Ln, 0.0))
            add("noseSneer" + sfx, "world", G(side * 16.0, -18.0, 9.0, 8.0),
                lambda F: v3(F, 0.0, 0.07 * F.Ln, 0.0))
            add("noseSneer" + sfx, "normal", G(side * 9.0, 12.0, 5.0, 8.0),
                lambda F: 0.04 * F.Ln)
            add("noseSneer" + sfx, "world", G(side * (ue - 19.0), 47.0, 7.0, 6.0),
                lambda F: v3(F, 0.0, -0.03 * F.Ln, 0.0))
        lips = G(0.0, vm, 0.9 * uc, 10.0)
        add("mouthPucker", "scale", G(0.0, vm, 1.2 * uc, 12.0), lambda F: v3(F, -0.40, -0.08, 0.0),
            lambda F: F.mouth_center)
        add("mouthPucker", "world", G(0.0, vm, 0.8 * uc, 9.0),
            lambda F: v3(F, 0.0, 0.0, 0.20 * F.Wm))
        add("mouthFunnel", "world", G(0.0, vm, uc, 10.0), lambda F: v3(F, 0.0, 0.0, 0.12 * F.Wm))
        add("mouthFunnel", "scale", G(0.0, vm, 1.1 * uc, 11.0), lambda F: v3(F, -0.22, 0.0, 0.0),
            lambda F: F.mouth_center)
        add("mouthFunnel", "world", up_lip * G(0.0, vm + 3.0, 0.7 * uc, 6.0),
            lambda F: v3(F, 0.0, 0.06 * F.Wm, 0.03 * F.Wm))
        add("mouthFunnel", "world", low_lip * G(0.0, vm - 3.0, 0.7 * uc, 6.0),
            lambda F: v3(F, 0.0, -0.07 * F.Wm, 0.03 * F.Wm))
        add("mouthClose", "scale", lips, lambda F: v3(F, 0.0, -0.12, 0.0), lambda F: F.lip_center)
        add("mouthClose", "world", lips, lambda F: v3(F, 0.0, 0.0, -0.02 * F.Wm))
        add("mouthRollLower", "world", low_lip * G(0.0, vm - 4.0, 0.9 * uc, 5.0),
            lambda F: v3(F, 0.0, 0.05 * F.Wm, -0.07 * F.Wm))
        add("mouthRollUpper", "world", up_lip * G(0.0, vm + 4.0, 0.9 * uc, 5.0),
            lambda F: v3(F, 0.0, -0.05 * F.Wm, -0.06 * F.Wm))
        add("mouthShrugLower", "world", low_lip * G(0.0, vm - 10.0, 0.8 * uc, 12.0),
            lambda F: v3(F, 0.0, 0.08 * F.Wm, 0.0))
        add("mouthShrugLower", "world", low_lip * G(0.0, vm - 10.0, 0.8 * uc, 12.0),
            lambda F: v3(F, 0.0, 0.0, 0.04 * F.Wm))
        add("mouthShrugUpper", "world", up_lip * G(0.0, vm + 5.0, 0.8 * uc, 7.0),
            lambda F: v3(F, 0.0, 0.06 * F.Wm, 0.0))
        add("mouthShrugUpper", "world", up_lip * G(0.0, vm + 5.0, 0.8 * uc, 7.0),
            lambda F: v3(F, 0.0, 0.0, 0.03 * F.Wm))
        add("jawForward", "world", self._w_jaw_side, lambda F: v3(F, 0.0, 0.0, 0.05 * F.Fw))
        self._terms = terms
        self._mouth_skin = G(0.0, vm - 3.0, 22.0, 14.0)
        self._mouth_support = np.flatnonzero(self._mouth_skin > _FALLOFF_CUT)
        self._jaw_support = np.flatnonzero(wj > 0)
        self._jaw_side_support = np.flatnonzero(self._w_jaw_side > 0)
        self._close_skin = wj * G(0.0, vm, 30.0, 10.0)

    def _displacements(self, surf0, F, w) -> np.ndarray:
        """Sum of the displacement terms of the expressions used in the batch, (B, n, 3).

        Per kind, the active terms' falloffs form a matrix (n, H) multiplied with their weighted
        amplitudes (H, B x 3); samples whose weight is 0 get exact zeros. Work is done in the
        (n, B, 3) layout.
        """
        b, n = surf0.shape[:2]
        active = [t for t in self._terms if np.any(w[:, t[0]] != 0)]
        if not active:
            return np.zeros((b, n, 3))
        groups: dict[str, list] = {"tangent": [], "normal": [], "world": [], "scale": []}
        for t in active:
            groups[t[1]].append(t)

        def falloffs(terms):
            m = np.zeros((n, len(terms)))
            for h, t in enumerate(terms):
                m[t[2], h] = t[3]
            return m

        def vectors(terms):
            return np.stack([np.broadcast_to(t[4](F), (b, 3)) * w[:, t[0], None]
                             for t in terms], axis=0)                     # (H, B, 3)

        def apply(m, a):
            return (m @ a.reshape(len(a), b * 3)).reshape(n, b, 3)

        disp = np.zeros((n, b, 3))
        normals = None
        if groups["tangent"] or groups["normal"]:
            normals = self._normals(surf0, layout="nb")
        if groups["world"]:
            disp += apply(falloffs(groups["world"]), vectors(groups["world"]))
        if groups["tangent"]:
            d = apply(falloffs(groups["tangent"]), vectors(groups["tangent"]))
            disp += d - _dot3(d, normals)[..., None] * normals
        if groups["normal"]:
            amp = np.stack([np.broadcast_to(t[4](F), (b,)) * w[:, t[0]]
                            for t in groups["normal"]], axis=0)             # (H, B)
            disp += (falloffs(groups["normal"]) @ amp)[..., None] * normals
        if groups["scale"]:
            m = falloffs(groups["scale"])
            k = vectors(groups["scale"])
            ctr = np.stack([t[5](F) for t in groups["scale"]], axis=0)     # (H, B, 3)
            disp += apply(m, k) * surf0.transpose(1, 0, 2) - apply(m, k * ctr)
        return disp.transpose(1, 0, 2)

    def _rotations(self, surf, F, w) -> np.ndarray:
        """Jaw opening (with mouthClose's counter-rotation of the lower lip), jaw sideways and
        mouth sideways: skinned rotations, each only where its angle is non-zero."""
        b = len(surf)
        wj = self._w_jaw
        sel_jaw = self._jaw_support
        y_axis = np.broadcast_to(np.array([0.0, 1.0, 0.0]), (b, 3))
        jaw_open = w[:, _EXP["jawOpen"]]
        close = np.minimum(w[:, _EXP["mouthClose"]], 1.0)
        jaw_side = w[:, _EXP["jawLeft"]] - w[:, _EXP["jawRight"]]
        mouth_side = w[:, _EXP["mouthLeft"]] - w[:, _EXP["mouthRight"]]
        radius = 0.45 * F.Fw
        mouth_pivot = F.mouth_center - np.stack([np.zeros(b), np.zeros(b), radius], axis=1)
        steps = (
            (jaw_open, sel_jaw, F.hinge, F.hinge_axis,
             lambda r: _JAW_ANGLE * (F.Wm[r] / self._wm0 * jaw_open[r])[:, None] * (
                 wj[sel_jaw][None] - 0.8 * close[r, None] * self._close_skin[sel_jaw][None])),
            (jaw_side, self._jaw_side_support, F.hinge, y_axis,
             lambda r: _JAW_SIDE_ANGLE * jaw_side[r, None]
             * self._w_jaw_side[self._jaw_side_support][None]),
            (mouth_side, self._mouth_support, mouth_pivot, y_axis,
             lambda r: (0.2 * F.Wm[r] / radius[r] * mouth_side[r])[:, None]
             * self._mouth_skin[self._mouth_support][None]),
        )
        for driver, sel, pivot, axis, angle_fn in steps:
            rows = np.flatnonzero(driver != 0)
            if not len(rows):
                continue
            idx = (rows[:, None], sel[None, :])
            surf = surf.copy()
            surf[idx] = _rotate_about(surf[idx], pivot[rows], axis[rows], angle_fn(rows))
        return surf

    def _eyelids(self, surf, eye: _Eye, lid, w, sfx) -> np.ndarray:
        """Rotate the lids about the eyeball's lateral axis; closures saturate at touching."""
        blink = np.minimum(w[:, _EXP["eyeBlink" + sfx]], 1.0)
        squint = np.minimum(w[:, _EXP["eyeSquint" + sfx]], 1.0)
        wide = w[:, _EXP["eyeWide" + sfx]]
        down = w[:, _EXP["eyeLookDown" + sfx]]
        up = w[:, _EXP["eyeLookUp" + sfx]]
        cheek = np.minimum(w[:, _EXP["cheekSquint" + sfx]], 1.0)
        c_up = 0.78 * blink + 0.08 * squint + 0.32 * down - 0.40 * wide - 0.20 * up
        c_low = 0.26 * blink + 0.38 * squint + 0.12 * cheek + 0.05 * up - 0.05 * down - 0.08 * wide
        if not (np.any(c_up != 0) or np.any(c_low != 0)):
            return surf
        total = c_up + c_low
        # Soft saturation of the total closure at 1 (the margins touching): x for x <= 0.9.
        sat = np.where(total > 0.9, 1.0 - 0.1 * np.exp(-(total - 0.9) / 0.1), total)
        factor = np.where(total > 0.9, sat / np.where(total > 0, total, 1.0), 1.0)
        c_up, c_low = c_up * factor, c_low * factor
        # Opening angle per slit column, from the identity's neutral margins (before expressions
        # move them) - here from the current surface, whose margins only the lids move.
        _, eu, zu = self._local(surf[:, lid["upper_margin"]], eye)
        _, el, zl = self._local(surf[:, lid["lower_margin"]], eye)
        alpha = np.arctan2(eu, zu) - np.arctan2(el, zl)                      # (B, cols)
        out = surf.copy()
        for sel, wv, m, c, sign in ((lid["sel_up"], lid["w_up"], lid["m_up"], c_up, -1.0),
                                    (lid["sel_low"], lid["w_low"], lid["m_low"], c_low, 1.0)):
            if not np.any(c != 0):
                continue
            ang = sign * c[:, None] * (alpha @ m.T) * wv[None]                # (B, S)
            _, eta, zeta = self._local(surf[:, sel], eye)
            # Turn the direction angle atan2(eta, zeta) by ang: exactly no move where ang = 0.
            sin, cos1 = np.sin(ang), np.cos(ang) - 1.0
            d_eta = eta * cos1 + zeta * sin
            d_zeta = zeta * cos1 - eta * sin
            out[:, sel] = surf[:, sel] + d_eta[..., None] * eye.up[:, None] + d_zeta[..., None] \
                * eye.fwd[:, None]
        return out
