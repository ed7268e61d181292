/* Compiled kernels of facefactor.geometry (the DR forward and inverse).
 *
 * Plain C99, no Python or NumPy API: the functions take raw pointers to C-contiguous float64 /
 * int64 arrays and are called through ctypes (facefactor/geometry/_kernels.py), which checks
 * every shape, dtype and contiguity before the call. Each function is the same maths as a
 * NumPy path that stays in the package as the reference (tests compare the two):
 *
 *   ff_nu            facefactor.geometry.deformation.DeformationGradients._nu_stacked
 *   ff_features      closed-form polar T = R S + axis-angle log R (deformation._polar_components,
 *                    _log_components), fused with assembling T from the one-ring product
 *   ff_branch_walk   DRSolver._make_consistent (rotation branch closest to the BFS parent's)
 *   ff_stack_t       DRSolver.gradient_components + PoissonSolver._stack (T = exp(w) S, stacked)
 *   ff_lsolve_unit / ff_usolve
 *                    sparse triangular solves with many right-hand sides (the SuperLU factor's L
 *                    and U in CSR), column-blocked so the right-hand-side rows stay in cache.
 *
 * Single-threaded on purpose: torch brings its own OpenMP runtime into the process and a second
 * one is asking for trouble; callers split work across processes instead.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define PY_SSIZE_T_CLEAN
#include <Python.h>

/* An importable module with no methods: `import facefactor.geometry._ckernels` gives ctypes the
 * path of this shared object. */
static struct PyModuleDef ff_module = {PyModuleDef_HEAD_INIT, "_ckernels", NULL, -1, NULL};
PyMODINIT_FUNC PyInit__ckernels(void) { return PyModule_Create(&ff_module); }

#define FF_SMALL 1e-6

/* The hot loops are compiled twice, for Haswell (AVX2, FMA) and for the baseline ISA, and the loader picks
 * one at run time (GCC function multiversioning), so one build runs on any x86-64 machine. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define FF_CLONES __attribute__((target_clones("arch=haswell", "default")))
#else
#define FF_CLONES
#endif

/* nu_i = n_i / sqrt|n_i| with n_i the sum of the raw cross products of the faces around i.
 * x: (V, 3B) [vertex, a * B + batch]; faces: (F, 3); out: (V, 3, B). */
FF_CLONES void ff_nu(int64_t nv, int64_t nb, int64_t nf, const double *x, const int64_t *faces, double *out)
{
    const int64_t row = 3 * nb;
    memset(out, 0, sizeof(double) * (size_t)(nv * row));
    for (int64_t f = 0; f < nf; ++f) {
        const int64_t i0 = faces[3 * f], i1 = faces[3 * f + 1], i2 = faces[3 * f + 2];
        const double *p0 = x + i0 * row, *p1 = x + i1 * row, *p2 = x + i2 * row;
        double *o0 = out + i0 * row, *o1 = out + i1 * row, *o2 = out + i2 * row;
        for (int64_t k = 0; k < nb; ++k) {
            const double a1 = p1[k] - p0[k], a2 = p1[nb + k] - p0[nb + k], a3 = p1[2 * nb + k] - p0[2 * nb + k];
            const double b1 = p2[k] - p0[k], b2 = p2[nb + k] - p0[nb + k], b3 = p2[2 * nb + k] - p0[2 * nb + k];
            const double n0 = a2 * b3 - a3 * b2, n1 = a3 * b1 - a1 * b3, n2 = a1 * b2 - a2 * b1;
            o0[k] += n0; o0[nb + k] += n1; o0[2 * nb + k] += n2;
            o1[k] += n0; o1[nb + k] += n1; o1[2 * nb + k] += n2;
            o2[k] += n0; o2[nb + k] += n1; o2[2 * nb + k] += n2;
        }
    }
    for (int64_t i = 0; i < nv; ++i) {
        double *o = out + i * row;
        for (int64_t k = 0; k < nb; ++k) {
            const double sq = o[k] * o[k] + o[nb + k] * o[nb + k] + o[2 * nb + k] * o[2 * nb + k];
            const double s = sq > 0.0 ? 1.0 / sqrt(sqrt(sq)) : 0.0;
            o[k] *= s; o[nb + k] *= s; o[2 * nb + k] *= s;
        }
    }
}

/* Axis-angle of a rotation (row-major 3x3), theta in [0, pi]; as deformation._log_components. */
static void log_rotation(const double r[9], double w[3])
{
    double c = (r[0] + r[4] + r[8] - 1.0) * 0.5;
    if (c > 1.0) c = 1.0;
    if (c < -1.0) c = -1.0;
    const double s0 = (r[7] - r[5]) * 0.5, s1 = (r[2] - r[6]) * 0.5, s2 = (r[3] - r[1]) * 0.5;
    const double sn = sqrt(s0 * s0 + s1 * s1 + s2 * s2);
    const double theta = atan2(sn, c);
    if (c >= 0.0) {
        const double f = sn > FF_SMALL ? theta / sn : 1.0 + sn * sn / 6.0;
        w[0] = s0 * f; w[1] = s1 * f; w[2] = s2 * f;
        return;
    }
    /* near pi: the axis from the symmetric part (R + R^T)/2 - c I = (1 - c) a a^T */
    const double m01 = 0.5 * (r[1] + r[3]), m02 = 0.5 * (r[2] + r[6]), m12 = 0.5 * (r[5] + r[7]);
    const double d0 = r[0] - c, d1 = r[4] - c, d2 = r[8] - c;
    double col[3];
    if (d0 >= d1 && d0 >= d2) { col[0] = d0; col[1] = m01; col[2] = m02; }
    else if (d1 >= d2) { col[0] = m01; col[1] = d1; col[2] = m12; }
    else { col[0] = m02; col[1] = m12; col[2] = d2; }
    const double nrm = sqrt(col[0] * col[0] + col[1] * col[1] + col[2] * col[2]);
    const double sign = (col[0] * s0 + col[1] * s1 + col[2] * s2) < 0.0 ? -1.0 : 1.0;
    const double f = sign * theta / nrm;
    w[0] = col[0] * f; w[1] = col[1] * f; w[2] = col[2] * f;
}

/* g = (00, 11, 22, 01, 02, 12) entries of M^T M for a row-major 3x3 M. */
static void gram3(const double m[9], double g[6])
{
    static const int a[6] = {0, 1, 2, 0, 0, 1}, b[6] = {0, 1, 2, 1, 2, 2};
    for (int k = 0; k < 6; ++k)
        g[k] = m[a[k]] * m[b[k]] + m[3 + a[k]] * m[3 + b[k]] + m[6 + a[k]] * m[6 + b[k]];
}

/* Closed-form polar decomposition T = R S (row-major 3x3), as deformation._polar_components.
 * Returns 0 where the closed form is unreliable (det T <= 0 or lam3 <= tol lam1): the caller
 * redoes those entries with the SVD. s6 = (S00, S01, S02, S11, S12, S22). */
static int polar(const double t[9], double rot[9], double s6[6], double tol)
{
    const double t00 = t[0], t01 = t[1], t02 = t[2], t10 = t[3], t11 = t[4], t12 = t[5];
    const double t20 = t[6], t21 = t[7], t22 = t[8];
    double c[6];
    gram3(t, c); /* C = T^T T */
    const double c00 = c[0], c11 = c[1], c22 = c[2], c01 = c[3], c02 = c[4], c12 = c[5];
    const double det_t = t00 * (t11 * t22 - t12 * t21) - t01 * (t10 * t22 - t12 * t20)
                       + t02 * (t10 * t21 - t11 * t20);
    const double q = (c00 + c11 + c22) / 3.0;
    const double b00 = c00 - q, b11 = c11 - q, b22 = c22 - q;
    const double off = c01 * c01 + c02 * c02 + c12 * c12;
    const double p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0;
    const double p = sqrt(p2);
    const double det_b = b00 * (b11 * b22 - c12 * c12) - c01 * (c01 * b22 - c12 * c02)
                       + c02 * (c01 * c12 - b11 * c02);
    double r = (p2 <= 1e-30 * q * q) ? 0.0 : det_b / (2.0 * p2 * p);
    if (r != r) return 0; /* NaN (non-finite T): the SVD path reports it */
    if (r < -1.0) r = -1.0;
    if (r > 1.0) r = 1.0;
    const double cphi = cos(acos(r) / 3.0);
    const double sphi = sqrt(fmax(1.0 - cphi * cphi, 0.0));
    const double lam1 = q + 2.0 * p * cphi;
    const double lam3 = q - p * (cphi + sqrt(3.0) * sphi);
    const double lam2 = 3.0 * q - lam1 - lam3;
    if (!(det_t > 0.0 && lam3 > tol * lam1)) return 0;
    const double m1 = sqrt(fmax(lam1, 0.0)), m2 = sqrt(fmax(lam2, 0.0)), m3 = sqrt(fmax(lam3, 0.0));
    const double i1 = m1 + m2 + m3, i2 = m1 * m2 + m2 * m3 + m3 * m1, i3 = m1 * m2 * m3;
    const double inv_den = 1.0 / ((m1 + m2) * (m2 + m3) * (m1 + m3));
    const double inv_i3 = 1.0 / i3;
    const double cm[9] = {c00, c01, c02, c01, c11, c12, c02, c12, c22};
    double d[6];
    gram3(cm, d); /* C^2 = C^T C */
    const double d00 = d[0], d11 = d[1], d22 = d[2], d01 = d[3], d02 = d[4], d12 = d[5];
    const double k1 = i1 * i1 - i2, k0 = i1 * i3;
    const double s00 = (k1 * c00 - d00 + k0) * inv_den, s11 = (k1 * c11 - d11 + k0) * inv_den;
    const double s22 = (k1 * c22 - d22 + k0) * inv_den, s01 = (k1 * c01 - d01) * inv_den;
    const double s02 = (k1 * c02 - d02) * inv_den, s12 = (k1 * c12 - d12) * inv_den;
    const double u00 = (c00 - i1 * s00 + i2) * inv_i3, u11 = (c11 - i1 * s11 + i2) * inv_i3;
    const double u22 = (c22 - i1 * s22 + i2) * inv_i3, u01 = (c01 - i1 * s01) * inv_i3;
    const double u02 = (c02 - i1 * s02) * inv_i3, u12 = (c12 - i1 * s12) * inv_i3;
    for (int a = 0; a < 3; ++a) {
        const double ta0 = t[3 * a], ta1 = t[3 * a + 1], ta2 = t[3 * a + 2];
        rot[3 * a] = ta0 * u00 + ta1 * u01 + ta2 * u02;
        rot[3 * a + 1] = ta0 * u01 + ta1 * u11 + ta2 * u12;
        rot[3 * a + 2] = ta0 * u02 + ta1 * u12 + ta2 * u22;
    }
    s6[0] = s00; s6[1] = s01; s6[2] = s02; s6[3] = s11; s6[4] = s12; s6[5] = s22;
    return 1;
}

/* DR features from the one-ring product y (3, V, 3, B) [column c, i, row a, batch], the normal
 * term nu (V, 3, B) and h (V, 3) (nu may be NULL: no normal term):
 *   T_i[a][c] = y[c, i, a, k] + nu[i, a, k] h[i, c].
 * out: (B, V, 9) features; bad: (V * B) bytes set to 1 where the SVD is needed (index i * B + k;
 * those rows of out are left for the caller). Returns the number of bad entries. */
FF_CLONES int64_t ff_features(int64_t nv, int64_t nb, const double *y, const double *nu, const double *h,
                    double *out, uint8_t *bad, double tol)
{
    int64_t nbad = 0;
    const int64_t plane = nv * 3 * nb; /* stride of y's column index c */
    for (int64_t i = 0; i < nv; ++i) {
        for (int64_t k = 0; k < nb; ++k) {
            double t[9], rot[9], s6[6], w[3];
            for (int a = 0; a < 3; ++a) {
                const double nua = nu ? nu[(i * 3 + a) * nb + k] : 0.0;
                for (int c = 0; c < 3; ++c) {
                    double v = y[c * plane + (i * 3 + a) * nb + k];
                    if (nu) v += nua * h[3 * i + c];
                    t[3 * a + c] = v;
                }
            }
            double *o = out + (k * nv + i) * 9;
            if (!polar(t, rot, s6, tol)) {
                bad[i * nb + k] = 1;
                ++nbad;
                continue;
            }
            bad[i * nb + k] = 0;
            log_rotation(rot, w);
            o[0] = w[0]; o[1] = w[1]; o[2] = w[2];
            for (int j = 0; j < 6; ++j) o[3 + j] = s6[j];
        }
    }
    return nbad;
}

/* For each of K meshes, walk the BFS order (order[j]'s parent is parent[j], j < m) and replace
 * each vertex's axis-angle w by the one of (theta + 2 pi k) axis, k in {-1, 0, 1}, closest to
 * its parent's (already updated) vector; ties keep the earlier candidate, as _closest_branch.
 * feats: (K, V, stride) with the rotation in the first 3 channels, updated in place. */
void ff_branch_walk(int64_t nk, int64_t nv, int64_t stride, double *feats, int64_t m,
                    const int64_t *order, const int64_t *parent)
{
    const double two_pi = 6.283185307179586;
    for (int64_t b = 0; b < nk; ++b) {
        double *fb = feats + b * nv * stride;
        for (int64_t j = 0; j < m; ++j) {
            double *w = fb + order[j] * stride;
            const double *tg = fb + parent[j] * stride;
            const double theta = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
            if (!(theta > 0.0)) continue; /* the zero vector has no other branch */
            const double ax0 = w[0] / theta, ax1 = w[1] / theta, ax2 = w[2] / theta;
            double best0 = w[0], best1 = w[1], best2 = w[2];
            double d0 = w[0] - tg[0], d1 = w[1] - tg[1], d2 = w[2] - tg[2];
            double best_d = d0 * d0 + d1 * d1 + d2 * d2;
            for (int s = -1; s <= 1; s += 2) {
                const double sh = two_pi * s;
                const double c0 = w[0] + sh * ax0, c1 = w[1] + sh * ax1, c2 = w[2] + sh * ax2;
                d0 = c0 - tg[0]; d1 = c1 - tg[1]; d2 = c2 - tg[2];
                const double d = d0 * d0 + d1 * d1 + d2 * d2;
                if (d < best_d - 1e-12) { best_d = d; best0 = c0; best1 = c1; best2 = c2; }
            }
            w[0] = best0; w[1] = best1; w[2] = best2;
        }
    }
}

/* T = exp(w) S for features (B, V, 9), written stacked for the right-hand-side product:
 * out (3V, 3B) with out[3 i + c, 3 k + a] = T_{k,i}[a][c]. As deformation._exp_components. */
FF_CLONES void ff_stack_t(int64_t nb, int64_t nv, const double *feats, double *out)
{
    const int64_t row = 3 * nb;
    for (int64_t i = 0; i < nv; ++i) { /* vertex outer: the writes of rows 3i..3i+2 are sequential */
        double *o = out + (3 * i) * row;
        for (int64_t k = 0; k < nb; ++k) {
            const double *f = feats + (k * nv + i) * 9;
            const double w0 = f[0], w1 = f[1], w2 = f[2];
            const double th2 = w0 * w0 + w1 * w1 + w2 * w2, th = sqrt(th2);
            double a, b;
            if (th < 1e-4) { a = 1.0 - th2 / 6.0; b = 0.5 - th2 / 24.0; }
            else { const double hs = sin(0.5 * th); a = sin(th) / th; b = 2.0 * hs * hs / th2; }
            const double c = 1.0 - b * th2;
            const double r[9] = {c + b * w0 * w0, b * w0 * w1 - a * w2, b * w0 * w2 + a * w1,
                                 b * w1 * w0 + a * w2, c + b * w1 * w1, b * w1 * w2 - a * w0,
                                 b * w2 * w0 - a * w1, b * w2 * w1 + a * w0, c + b * w2 * w2};
            const double s[9] = {f[3], f[4], f[5], f[4], f[6], f[7], f[5], f[7], f[8]};
            for (int aa = 0; aa < 3; ++aa) {
                for (int cc = 0; cc < 3; ++cc) {
                    o[cc * row + 3 * k + aa] = r[3 * aa] * s[cc] + r[3 * aa + 1] * s[3 + cc]
                                             + r[3 * aa + 2] * s[6 + cc];
                }
            }
        }
    }
}

#ifndef FF_BLOCK
#define FF_BLOCK 32 /* right-hand-side columns per pass: 32 doubles = 4 cache lines per row */
#endif

/* Solve L x = b in place for a unit lower-triangular CSR L (entries with j >= i are ignored);
 * x: (n, m) row-major. */
FF_CLONES void ff_lsolve_unit(int64_t n, int64_t m, const int64_t *indptr, const int64_t *indices,
                    const double *data, double *x)
{
    for (int64_t c0 = 0; c0 < m; c0 += FF_BLOCK) {
        const int64_t bw = m - c0 < FF_BLOCK ? m - c0 : FF_BLOCK;
        for (int64_t i = 0; i < n; ++i) {
            double acc[FF_BLOCK];
            double *xi = x + i * m + c0;
            for (int64_t c = 0; c < bw; ++c) acc[c] = xi[c];
            for (int64_t p = indptr[i]; p < indptr[i + 1]; ++p) {
                const int64_t j = indices[p];
                if (j >= i) continue;
                const double v = data[p];
                const double *xj = x + j * m + c0;
                for (int64_t c = 0; c < bw; ++c) acc[c] -= v * xj[c];
            }
            for (int64_t c = 0; c < bw; ++c) xi[c] = acc[c];
        }
    }
}

/* Solve U x = b in place for an upper-triangular CSR U with its diagonal stored (entries with
 * j < i are ignored); x: (n, m) row-major. Returns the first row with a zero diagonal, or -1. */
FF_CLONES int64_t ff_usolve(int64_t n, int64_t m, const int64_t *indptr, const int64_t *indices,
                  const double *data, double *x)
{
    for (int64_t c0 = 0; c0 < m; c0 += FF_BLOCK) {
        const int64_t bw = m - c0 < FF_BLOCK ? m - c0 : FF_BLOCK;
        for (int64_t i = n - 1; i >= 0; --i) {
            double acc[FF_BLOCK];
            double diag = 0.0;
            double *xi = x + i * m + c0;
            for (int64_t c = 0; c < bw; ++c) acc[c] = xi[c];
            for (int64_t p = indptr[i]; p < indptr[i + 1]; ++p) {
                const int64_t j = indices[p];
                if (j == i) { diag = data[p]; continue; }
                if (j < i) continue;
                const double v = data[p];
                const double *xj = x + j * m + c0;
                for (int64_t c = 0; c < bw; ++c) acc[c] -= v * xj[c];
            }
            if (diag == 0.0) return i;
            const double inv = 1.0 / diag;
            for (int64_t c = 0; c < bw; ++c) xi[c] = acc[c] * inv;
        }
    }
    return -1;
}

