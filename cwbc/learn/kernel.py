"""The C kernel behind :class:`~cwbc.learn.fast.FastHybrid`: the whole integration of the hybrid
backbone, value and forward-mode tangents, in one call.

In numpy the integration is ~70 right-hand-side evaluations of ~20 small array operations
each, and for one ``q`` their interpreter overhead costs as much as the arithmetic; here the
loop runs in C.  The source below is compiled once per machine with the system C compiler
(``$CC``, ``cc`` or ``gcc``; ``-O3 -march=native``) into ``$CWBC_BUILD_DIR`` (default
``~/.cache/cwbc/codegen``), named by a hash of the source and the flags, written atomically,
and loaded with ctypes.  The trained weights are arguments, not compiled in: one library
serves every model.

The arithmetic is the one of :mod:`.fast` (and so of :class:`~cwbc.learn.anode.HybridBackbone`):
the same right-hand side, the same solver steps and coefficient tables, float64 state and
backbone; only the summation order inside the matrix products differs (round-off, ~1e-16
relative).  The matrix products are register-blocked micro-kernels over the weights packed in
column blocks of 8 (``pack_weights``):

* value-only batches: float64, up to 6 rows x 8 columns per block;
* value and tangents of one ``q`` (a Jacobian): the value row in float64 and the ``nq``
  tangent rows in float32 (8 lanes per AVX register instead of 4) in one pass over a float32
  copy of the weights.  Weights trained in float32 are float32 numbers, so the value row
  reads the float32 copy, converted exactly, and keeps float64 products (half the memory
  traffic, the same numbers); a layer whose weights are not (the first, which holds the input
  scale, or a model trained in float64) uses its float64 weights for the value row.  With
  ``Wf = NULL`` (``jacobian_precision="float64"``) every row is float64.

AVX2 + FMA intrinsics are used when the compiler targets them (``-march=native``), portable
vector extensions otherwise.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
from pathlib import Path

import numpy as np

__all__ = ["C_SOURCE", "SOLVER_IDS", "load_kernel", "pack_weights", "BLOCK"]

log = logging.getLogger(__name__)

#: columns per packed weight block (two 4-wide double vectors)
BLOCK = 8
#: solver names -> kernel solver id
SOLVER_IDS = {"fixed_adams": 0, "implicit_adams": 0, "explicit_adams": 1, "rk4": 2, "midpoint": 3, "euler": 4}
FLAGS = ("-O3", "-march=native", "-funroll-loops")

C_SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef double v4 __attribute__((vector_size(32), aligned(8)));
typedef float v8f __attribute__((vector_size(32), aligned(4)));

/* out[r][jb..jb+8) for RB rows: in (RB, K) row stride ldin, packed weight block w (K, 8) */
static inline __attribute__((always_inline)) void block_rows(const int RB, int K, const double *in, int ldin,
                                                             const double *w, double *out, int ldout) {
    v4 a0[6], a1[6];
    for (int r = 0; r < RB; ++r) {
        a0[r] = (v4){0.0, 0.0, 0.0, 0.0};
        a1[r] = a0[r];
    }
    for (int k = 0; k < K; ++k) {
        v4 w0 = *(const v4 *)(w + 8 * k);
        v4 w1 = *(const v4 *)(w + 8 * k + 4);
        for (int r = 0; r < RB; ++r) {
            double x = in[r * ldin + k];
            v4 xv = {x, x, x, x};
            a0[r] += xv * w0;
            a1[r] += xv * w1;
        }
    }
    for (int r = 0; r < RB; ++r) {
        *(v4 *)(out + r * ldout) = a0[r];
        *(v4 *)(out + r * ldout + 4) = a1[r];
    }
}

/* out (R, np) = in (R, K) @ W, W packed as [np / 8][K][8] */
static void gemm(int R, int K, int np, const double *in, int ldin, const double *Wp, double *out, int ldout) {
    for (int jb = 0; jb < np; jb += 8) {
        const double *w = Wp + (size_t)jb * K;
        int r = 0;
        for (; r + 6 <= R; r += 6) block_rows(6, K, in + r * ldin, ldin, w, out + r * ldout + jb, ldout);
        switch (R - r) {
            case 1: block_rows(1, K, in + r * ldin, ldin, w, out + r * ldout + jb, ldout); break;
            case 2: block_rows(2, K, in + r * ldin, ldin, w, out + r * ldout + jb, ldout); break;
            case 3: block_rows(3, K, in + r * ldin, ldin, w, out + r * ldout + jb, ldout); break;
            case 4: block_rows(4, K, in + r * ldin, ldin, w, out + r * ldout + jb, ldout); break;
            case 5: block_rows(5, K, in + r * ldin, ldin, w, out + r * ldout + jb, ldout); break;
            default: break;
        }
    }
}

/* float32 products for the tangent rows: out[r][jb..jb+8) for RB (<= 12) rows of float
   inputs (RB, K), weight block wf (K, 8) floats; the outputs are written as double */
static inline __attribute__((always_inline)) void block_rows_f(const int RB, int K, const float *in,
                                                               const float *wf, double *out, int ldout) {
    v8f a[12];
    for (int r = 0; r < RB; ++r) a[r] = (v8f){0, 0, 0, 0, 0, 0, 0, 0};
    for (int k = 0; k < K; ++k) {
        v8f w = *(const v8f *)(wf + 8 * k);
        for (int r = 0; r < RB; ++r) {
            float x = in[r * K + k];
            v8f xv = {x, x, x, x, x, x, x, x};
            a[r] += xv * w;
        }
    }
    for (int r = 0; r < RB; ++r)
        for (int j = 0; j < 8; ++j) out[r * ldout + j] = (double)a[r][j];
}

/* out (R, np) = inf (R, K) @ W in float32 */
static void gemm_f(int R, int K, int np, const float *inf, const float *Wf, double *out, int ldout) {
    for (int jb = 0; jb < np; jb += 8) {
        const float *w = Wf + (size_t)jb * K;
        int r = 0;
        for (; r + 12 <= R; r += 12) block_rows_f(12, K, inf + r * K, w, out + r * ldout + jb, ldout);
#define CWBC_CASE(n) case n: block_rows_f(n, K, inf + r * K, w, out + r * ldout + jb, ldout); break;
        switch (R - r) {
            CWBC_CASE(1) CWBC_CASE(2) CWBC_CASE(3) CWBC_CASE(4) CWBC_CASE(5) CWBC_CASE(6)
            CWBC_CASE(7) CWBC_CASE(8) CWBC_CASE(9) CWBC_CASE(10) CWBC_CASE(11)
            default: break;
        }
#undef CWBC_CASE
    }
}

/* the value row (double, from float32 weights converted exactly: used only when the trained
   weights are float32 numbers) and RB (<= 10) float32 tangent rows, in one pass over wf */
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
static inline __attribute__((always_inline)) void block_fused(const int RB, int K, const double *x0,
                                                              const float *in, const float *wf, double *out,
                                                              int ldout) {
    __m256d v0 = _mm256_setzero_pd(), v1 = _mm256_setzero_pd();
    __m256 a[10];
    for (int r = 0; r < RB; ++r) a[r] = _mm256_setzero_ps();
    for (int k = 0; k < K; ++k) {
        const float *wk = wf + 8 * k;
        __m256d xd = _mm256_broadcast_sd(x0 + k);
        v0 = _mm256_fmadd_pd(xd, _mm256_cvtps_pd(_mm_loadu_ps(wk)), v0);
        v1 = _mm256_fmadd_pd(xd, _mm256_cvtps_pd(_mm_loadu_ps(wk + 4)), v1);
        __m256 w = _mm256_loadu_ps(wk);
        for (int r = 0; r < RB; ++r) a[r] = _mm256_fmadd_ps(_mm256_broadcast_ss(in + r * K + k), w, a[r]);
    }
    _mm256_storeu_pd(out, v0);
    _mm256_storeu_pd(out + 4, v1);
    for (int r = 0; r < RB; ++r) {
        double *o = out + (r + 1) * ldout;
        _mm256_storeu_pd(o, _mm256_cvtps_pd(_mm256_castps256_ps128(a[r])));
        _mm256_storeu_pd(o + 4, _mm256_cvtps_pd(_mm256_extractf128_ps(a[r], 1)));
    }
}
#else
static inline __attribute__((always_inline)) void block_fused(const int RB, int K, const double *x0,
                                                              const float *in, const float *wf, double *out,
                                                              int ldout) {
    double v[8] = {0};
    float a[10][8] = {{0}};
    for (int k = 0; k < K; ++k) {
        const float *wk = wf + 8 * k;
        for (int j = 0; j < 8; ++j) v[j] += x0[k] * (double)wk[j];
        for (int r = 0; r < RB; ++r)
            for (int j = 0; j < 8; ++j) a[r][j] += in[r * K + k] * wk[j];
    }
    for (int j = 0; j < 8; ++j) out[j] = v[j];
    for (int r = 0; r < RB; ++r)
        for (int j = 0; j < 8; ++j) out[(r + 1) * ldout + j] = (double)a[r][j];
}
#endif

/* one configuration's rows: out (1 + T, np) = in (1 + T, K) @ W; the value row in float64 (Wd,
   or the float32 weights converted when Wd is NULL), the T tangent rows in float32 */
static void gemm_mixed(int T, int K, int np, const double *in, int ldin, const double *Wd, const float *Wf,
                       float *inf, double *out, int ldout) {
    for (int r = 0; r < T; ++r)
        for (int k = 0; k < K; ++k) inf[r * K + k] = (float)in[(r + 1) * ldin + k];
    int t0 = 0;
    if (Wd != NULL) {
        gemm(1, K, np, in, ldin, Wd, out, ldout);
    } else {
        t0 = T < 10 ? T : 10;
        for (int jb = 0; jb < np; jb += 8) {
            const float *w = Wf + (size_t)jb * K;
#define CWBC_CASE(n) case n: block_fused(n, K, in, inf, w, out + jb, ldout); break;
            switch (t0) {
                CWBC_CASE(0) CWBC_CASE(1) CWBC_CASE(2) CWBC_CASE(3) CWBC_CASE(4) CWBC_CASE(5)
                CWBC_CASE(6) CWBC_CASE(7) CWBC_CASE(8) CWBC_CASE(9) CWBC_CASE(10)
                default: break;
            }
#undef CWBC_CASE
        }
    }
    if (T > t0) gemm_f(T - t0, K, np, inf + (size_t)t0 * K, Wf, out + (1 + t0) * ldout, ldout);
}

typedef struct {
    int B, C, T, D, NIN, L, time_input, maxw;
    const int *kin, *npw;            /* per layer: input size, padded output width */
    const double *W, *bias;          /* all layers, concatenated */
    const long *woff, *boff;
    const float *Wf; /* float32 copy of W (same layout), NULL: tangents in float64 */
    const int *f32_exact; /* per layer: W == (double) Wf, the value row may read Wf */
    const double *out_scale;
    double slope;
    /* segment context */
    double *U, *dU, *h, *dh, *s0, *ds0;
    /* work */
    double *N, *X, *A, *Bf;
    float *Xf;
} ctx_t;

static void rhs(ctx_t *c, double tau, const double *Y, double *F) {
    const int B = c->B, C = c->C, T = c->T, D = c->D, NIN = c->NIN;
    for (int b = 0; b < B; ++b) {
        const double *R0 = Y + (size_t)b * C * D + 3;
        const double *Ub = c->U + 9 * b;
        for (int cc = 0; cc < C; ++cc) {
            int row = b * C + cc;
            const double *y = Y + (size_t)row * D;
            const double *Rc = y + 3;
            double *n = c->N + (size_t)row * D;
            n[0] = Rc[2]; n[1] = Rc[5]; n[2] = Rc[8];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) {
                    double v = Rc[3 * i] * Ub[j] + Rc[3 * i + 1] * Ub[3 + j] + Rc[3 * i + 2] * Ub[6 + j];
                    if (cc > 0) {
                        const double *dU = c->dU + ((size_t)b * T + cc - 1) * 9;
                        v += R0[3 * i] * dU[j] + R0[3 * i + 1] * dU[3 + j] + R0[3 * i + 2] * dU[6 + j];
                    }
                    n[3 + 3 * i + j] = v;
                }
            for (int j = 12; j < D; ++j) n[j] = 0.0;
            double *x = c->X + (size_t)row * NIN;
            memcpy(x, y, sizeof(double) * D);
            if (c->time_input)
                x[D] = cc == 0 ? c->s0[b] + c->h[b] * tau
                               : c->ds0[(size_t)b * T + cc - 1] + c->dh[(size_t)b * T + cc - 1] * tau;
        }
    }
    const int R = B * C;
    double *A = c->A, *Bf = c->Bf;
    const double *in = c->X;
    int ldin = NIN;
    for (int l = 0; l < c->L; ++l) {
        int np = c->npw[l];
        if (l > 0) { /* LeakyReLU of the previous layer: x * mask(value row) on every row */
            for (int b = 0; b < B; ++b) {
                double *a = A + (size_t)b * C * ldin;
                for (int j = 0; j < ldin; ++j) {
                    double m = a[j] > 0.0 ? 1.0 : c->slope;
                    for (int cc = 0; cc < C; ++cc) a[(size_t)cc * ldin + j] *= m;
                }
            }
            in = A;
        }
        if (C == 1 || c->Wf == NULL) {
            gemm(R, c->kin[l], np, in, ldin, c->W + c->woff[l], Bf, np);
        } else {
            for (int b = 0; b < B; ++b) {
                const double *ib = in + (size_t)b * C * ldin;
                double *ob = Bf + (size_t)b * C * np;
                gemm_mixed(C - 1, c->kin[l], np, ib, ldin, c->f32_exact[l] ? NULL : c->W + c->woff[l],
                           c->Wf + c->woff[l], c->Xf, ob, np);
            }
        }
        const double *bl = c->bias + c->boff[l];
        for (int b = 0; b < B; ++b) {
            double *o = Bf + (size_t)b * C * np;
            for (int j = 0; j < np; ++j) o[j] += bl[j];
        }
        double *tmp = A; A = Bf; Bf = tmp;
        ldin = np;
    }
    /* A: output layer (R, ldin); residual = tanh(o) * out_scale */
    for (int b = 0; b < B; ++b) {
        const double hb = c->h[b];
        const double *o0 = A + (size_t)b * C * ldin;
        const double *n0 = c->N + (size_t)b * C * D;
        double *f0 = F + (size_t)b * C * D;
        for (int j = 0; j < D; ++j) {
            double t = tanh(o0[j]);
            double g0 = n0[j] + t * c->out_scale[j];
            f0[j] = g0 * hb;
            double ds = (1.0 - t * t) * c->out_scale[j];
            for (int cc = 1; cc < C; ++cc) {
                double dn = c->N[((size_t)b * C + cc) * D + j] + o0[(size_t)cc * ldin + j] * ds;
                F[((size_t)b * C + cc) * D + j] = dn * hb + g0 * c->dh[(size_t)b * T + cc - 1];
            }
        }
    }
    c->A = A; c->Bf = Bf;
}

static void hat(double u0, double u1, double u2, double *M) {
    M[0] = 0.0; M[1] = -u2; M[2] = u1;
    M[3] = u2; M[4] = 0.0; M[5] = -u0;
    M[6] = -u1; M[7] = u0; M[8] = 0.0;
}

/* y = a + s * b (element-wise, n) */
static void axpy(int n, const double *a, double s, const double *b, double *y) {
    for (int i = 0; i < n; ++i) y[i] = a[i] + b[i] * s;
}

int cwbc_hybrid_eval(int B, int nq, int nseg, int pps, int tangents, const double *q, const double *l0,
                     const double *dseg, const int *ksteps, const double *q_mid, const double *q_half,
                     int time_input, int L, const int *kin, const int *npw, const double *W, const long *woff,
                     const double *bias, const long *boff, const float *Wf, const int *f32_exact, const double *out_scale, double slope, int solver,
                     int max_order, const double *bash, const double *moul, double *pts) {
    const int T = tangents ? nq : 0, C = 1 + T, D = 12 + nq, NIN = D + (time_input ? 1 : 0);
    const int R = B * C, n_el = R * D, m = nseg * pps;
    int maxw = NIN;
    for (int l = 0; l < L; ++l) if (npw[l] > maxw) maxw = npw[l];
    int nh_max = max_order - 1;
    size_t total = (size_t)n_el * (9 + nh_max) + (size_t)R * NIN + 2 * (size_t)R * maxw + 9 * (size_t)B * (1 + T)
                   + (size_t)B * (2 + 2 * T);
    double *mem = (double *)calloc(total, sizeof(double));
    float *memf = (float *)calloc((size_t)R * maxw, sizeof(float));
    if (!mem || !memf) {
        free(mem);
        free(memf);
        return -1;
    }
    double *p = mem;
    double *Y = p; p += n_el;
    double *yt = p; p += n_el;
    double *f0 = p; p += n_el;
    double *k2 = p; p += n_el;
    double *k3 = p; p += n_el;
    double *k4 = p; p += n_el;
    double *dy = p; p += n_el;
    double *dl = p; p += n_el;
    double *hist[24];
    for (int i = 0; i < nh_max; ++i) { hist[i] = p; p += n_el; }
    ctx_t c = {B, C, T, D, NIN, L, time_input, maxw, kin, npw, W, bias, woff, boff, Wf, f32_exact, out_scale, slope};
    c.X = p; p += (size_t)R * NIN;
    c.A = p; p += (size_t)R * maxw;
    c.Bf = p; p += (size_t)R * maxw;
    c.N = p; p += n_el;
    c.Xf = memf;
    c.U = p; p += 9 * (size_t)B;
    c.dU = p; p += 9 * (size_t)B * T;
    c.h = p; p += B;
    c.s0 = p; p += B;
    c.dh = p; p += (size_t)B * T;
    c.ds0 = p; p += (size_t)B * T;

    for (int b = 0; b < B; ++b) {
        double *y = Y + (size_t)b * C * D;
        y[3] = y[7] = y[11] = 1.0;
        for (int j = 0; j < nq; ++j) {
            y[12 + j] = (q[(size_t)b * nq + j] - q_mid[j]) / q_half[j];
            if (T) y[(size_t)(1 + j) * D + 12 + j] = 1.0 / q_half[j];
        }
    }
    int nh = 0;
    for (int i = 0; i < nseg; ++i) {
        const int k = ksteps[i], n = pps * k;
        for (int b = 0; b < B; ++b) {
            const double *qb = q + (size_t)b * nq;
            double l = l0[i] + qb[3 * i], ld = l * dseg[i];
            double u0 = -qb[3 * i + 2] / ld, u1 = qb[3 * i + 1] / ld;
            hat(u0, u1, 0.0, c.U + 9 * b);
            c.h[b] = l / n;
            if (T) {
                memset(c.dU + 9 * (size_t)b * T, 0, sizeof(double) * 9 * T);
                memset(c.dh + (size_t)b * T, 0, sizeof(double) * T);
                hat(-u0 / l, -u1 / l, 0.0, c.dU + 9 * ((size_t)b * T + 3 * i));
                hat(0.0, 1.0 / ld, 0.0, c.dU + 9 * ((size_t)b * T + 3 * i + 1));
                hat(-1.0 / ld, 0.0, 0.0, c.dU + 9 * ((size_t)b * T + 3 * i + 2));
                c.dh[(size_t)b * T + 3 * i] = 1.0 / n;
            }
        }
        nh = 0; /* every segment is one solver call: the Adams history restarts */
        for (int step = 0; step < n; ++step) {
            double t0 = (double)step;
            int rk = solver == 2;
            if (solver <= 1) {
                double *last = hist[nh_max - 1];
                for (int h = nh_max - 1; h > 0; --h) hist[h] = hist[h - 1];
                hist[0] = last;
                rhs(&c, t0, Y, hist[0]);
                if (nh < nh_max) ++nh;
                int order = nh;
                if (order < 3) {
                    memcpy(f0, hist[0], sizeof(double) * n_el);
                    rk = 1;
                } else {
                    const double *bc = bash + order * (max_order + 1);
                    for (int e = 0; e < n_el; ++e) {
                        double s = 0.0;
                        for (int h = 0; h < order; ++h) s += bc[h] * hist[h][e];
                        dy[e] = s;
                    }
                    if (solver == 0) {
                        const double *mc = moul + (order + 1) * (max_order + 1);
                        for (int e = 0; e < n_el; ++e) {
                            double s = 0.0;
                            for (int h = 0; h < order; ++h) s += mc[h + 1] * hist[h][e];
                            dl[e] = s;
                            yt[e] = Y[e] + dy[e];
                        }
                        rhs(&c, t0 + 1.0, yt, k2);
                        for (int e = 0; e < n_el; ++e) dy[e] = mc[0] * k2[e] + dl[e];
                    }
                }
            } else {
                rhs(&c, t0, Y, f0);
                if (solver == 3) {
                    axpy(n_el, Y, 0.5, f0, yt);
                    rhs(&c, t0 + 0.5, yt, dy);
                } else if (solver == 4) {
                    memcpy(dy, f0, sizeof(double) * n_el);
                }
            }
            if (rk) { /* torchdiffeq's 3/8-rule RK4 */
                axpy(n_el, Y, 1.0 / 3.0, f0, yt);
                rhs(&c, t0 + 1.0 / 3.0, yt, k2);
                for (int e = 0; e < n_el; ++e) yt[e] = Y[e] + (k2[e] - f0[e] * (1.0 / 3.0));
                rhs(&c, t0 + 2.0 / 3.0, yt, k3);
                for (int e = 0; e < n_el; ++e) yt[e] = Y[e] + (f0[e] - k2[e] + k3[e]);
                rhs(&c, t0 + 1.0, yt, k4);
                for (int e = 0; e < n_el; ++e) dy[e] = (f0[e] + 3.0 * (k2[e] + k3[e]) + k4[e]) * 0.125;
            }
            for (int e = 0; e < n_el; ++e) Y[e] = Y[e] + dy[e];
            if ((step + 1) % k == 0) {
                int pt = i * pps + (step + 1) / k - 1;
                for (int r = 0; r < R; ++r)
                    for (int a = 0; a < 3; ++a) pts[((size_t)r * m + pt) * 3 + a] = Y[(size_t)r * D + a];
            }
        }
        for (int b = 0; b < B; ++b) {
            c.s0[b] += l0[i] + q[(size_t)b * nq + 3 * i];
            if (T) c.ds0[(size_t)b * T + 3 * i] += 1.0;
        }
    }
    free(mem);
    free(memf);
    return 0;
}
"""


def pack_weights(W: np.ndarray) -> tuple[np.ndarray, int]:
    """``W (K, n)`` -> the kernel's layout ``[ceil(n / 8)][K][8]`` (zero-padded columns), flat,
    and the padded width."""
    K, n = W.shape
    npad = -(-n // BLOCK) * BLOCK
    Wp = np.zeros((K, npad))
    Wp[:, :n] = W
    return np.ascontiguousarray(Wp.reshape(K, npad // BLOCK, BLOCK).transpose(1, 0, 2)).reshape(-1), npad


_LIB: ctypes.CDLL | None = None
_FAILED: list[str] = []  # the reason the kernel is unavailable in this process (tried once)


def _build_dir() -> Path:
    from ..model.symbolic import default_build_dir

    return default_build_dir()


def load_kernel(compiler: str | None = None) -> ctypes.CDLL | None:
    """The compiled kernel (compiled on first use), or None when no C compiler is available,
    compiling fails or the build folder is not writable (logged once per process); the caller
    then falls back to numpy."""
    global _LIB
    if _LIB is not None or _FAILED:
        return _LIB
    key = hashlib.sha1((C_SOURCE + " ".join(FLAGS) + platform.machine() + platform.node()).encode()).hexdigest()[:16]
    lib = _build_dir() / f"cwbc_hybrid_kernel_{key}.so"
    try:
        if not lib.exists():
            why = _compile(lib, compiler or os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc"))
            if why:
                log.warning("FastHybrid kernel unavailable (%s): evaluating in numpy, several times slower", why)
                _FAILED.append(why)
                return None
        dll = ctypes.CDLL(str(lib))
    except OSError as exc:
        log.warning("FastHybrid kernel unavailable (%s): evaluating in numpy, several times slower", exc)
        _FAILED.append(str(exc))
        return None
    dll.cwbc_hybrid_eval.restype = ctypes.c_int
    _LIB = dll
    return dll


def _compile(lib: Path, cc: str | None) -> str:
    """Compile the kernel into ``lib`` (atomically: concurrent workers may race); the reason
    it failed, or "" on success."""
    if cc is None:
        return "no C compiler: set CC or install gcc"
    lib.parent.mkdir(parents=True, exist_ok=True)
    src = lib.with_suffix(f".{os.getpid()}.c")
    tmp = lib.with_suffix(f".{os.getpid()}.tmp")
    src.write_text(C_SOURCE, encoding="utf-8")
    try:
        cmd = [cc, "-shared", "-fPIC", *FLAGS, str(src), "-o", str(tmp), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:  # some compilers reject -march=native
            cmd = [c for c in cmd if c != "-march=native"]
            res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            return f"{' '.join(cmd)} failed: {res.stderr.strip()[:500]}"
        os.replace(tmp, lib)
        return ""
    finally:
        src.unlink(missing_ok=True)
        tmp.unlink(missing_ok=True)
