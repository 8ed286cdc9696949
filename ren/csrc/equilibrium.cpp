// Acyclic equilibrium layer of a REN, forward and implicit backward, plus a whole
// single-sample step for deployment.
//
// The layer solves w = sigma(D11 w + b) with D11 strictly lower triangular, so
// w_i = sigma(b_i + sum_{j<i} D11[i, j] w_j) is exact in q sequential steps.
// Batches are processed in tiles of TILE samples stored neuron-major (tile[i][s]),
// so the inner loop runs across samples, is contiguous and vectorises; a
// per-sample loop was measured ~28x slower (see shared/reference/ren.md).
//
// Backward (implicit-function theorem): with J = diag(sigma'(v)) and incoming g = dL/dw,
// y = dL/dv solves y_i = J_i (g_i + sum_{k>i} D11[k, i] y_k): the same triangular
// structure run in reverse, as dot products with rows of D11^T (passed in, computed once
// per rollout by the caller). dL/db = y and dL/dD11 = tril(y^T w, -1) are formed by the caller.
//
// Activations: 0 = tanh, 1 = relu, 2 = identity (all slope-restricted to [0, 1]).
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>
#include <algorithm>

namespace {

template <typename T> inline T act_apply(T v, int act) {
    if (act == 0) return std::tanh(v);
    if (act == 1) return v > T(0) ? v : T(0);
    return v;
}

// sigma'(v) written in terms of w = sigma(v), so the backward needs only the saved output.
template <typename T> inline T act_slope_from_output(T w, int act) {
    if (act == 0) return T(1) - w * w;
    if (act == 1) return w > T(0) ? T(1) : T(0);
    return T(1);
}

// Dot product in GCC vector extensions (any target), four independent vector accumulators: hides FMA
// latency without -ffast-math (a single-accumulator loop was measured 5x slower for the step below).
template <typename T>
inline T dot(const T* __restrict a, const T* __restrict b, int64_t len) {
    typedef T vec __attribute__((vector_size(32)));
    constexpr int W = 32 / sizeof(T);
    vec p0 = {}, p1 = {}, p2 = {}, p3 = {};
    int64_t k = 0;
    for (; k + 4 * W <= len; k += 4 * W) {
        vec a0, a1, a2, a3, x0, x1, x2, x3;
        std::memcpy(&a0, a + k, sizeof(vec));
        std::memcpy(&a1, a + k + W, sizeof(vec));
        std::memcpy(&a2, a + k + 2 * W, sizeof(vec));
        std::memcpy(&a3, a + k + 3 * W, sizeof(vec));
        std::memcpy(&x0, b + k, sizeof(vec));
        std::memcpy(&x1, b + k + W, sizeof(vec));
        std::memcpy(&x2, b + k + 2 * W, sizeof(vec));
        std::memcpy(&x3, b + k + 3 * W, sizeof(vec));
        p0 += a0 * x0;
        p1 += a1 * x1;
        p2 += a2 * x2;
        p3 += a3 * x3;
    }
    for (; k + W <= len; k += W) {
        vec a0, x0;
        std::memcpy(&a0, a + k, sizeof(vec));
        std::memcpy(&x0, b + k, sizeof(vec));
        p0 += a0 * x0;
    }
    vec pv = (p0 + p1) + (p2 + p3);
    T s = T(0);
    for (int j = 0; j < W; ++j) s += pv[j];
    for (; k < len; ++k) s += a[k] * b[k];
    return s;
}

template <typename T> constexpr int tile_size() { return 64 / (int)sizeof(T) * 2; }  // 16 doubles, 32 floats

template <typename T>
void eq_forward(int64_t B, int64_t q, const T* __restrict D11, const T* __restrict b,
                T* __restrict w, int act) {
    constexpr int TS = tile_size<T>();
    std::vector<T> buf((size_t)q * TS);
    T* __restrict wt = buf.data();
    alignas(64) T acc[TS];
    for (int64_t s0 = 0; s0 < B; s0 += TS) {
        const int ns = (int)std::min<int64_t>(TS, B - s0);
        for (int64_t i = 0; i < q; ++i) {
            for (int s = 0; s < TS; ++s) acc[s] = s < ns ? b[(s0 + s) * q + i] : T(0);
            const T* __restrict row = D11 + i * q;
            for (int64_t j = 0; j < i; ++j) {
                const T d = row[j];
                const T* __restrict wj = wt + j * TS;
#pragma GCC ivdep
                for (int s = 0; s < TS; ++s) acc[s] += d * wj[s];
            }
            T* __restrict wi = wt + i * TS;
            for (int s = 0; s < TS; ++s) wi[s] = act_apply(acc[s], act);
        }
        for (int s = 0; s < ns; ++s)
            for (int64_t i = 0; i < q; ++i) w[(s0 + s) * q + i] = wt[i * TS + s];
    }
}

template <typename T>
void eq_backward(int64_t B, int64_t q, const T* __restrict D11T, const T* __restrict w,
                 const T* __restrict g, T* __restrict y, int act) {
    constexpr int TS = tile_size<T>();
    std::vector<T> ybuf((size_t)q * TS), jbuf((size_t)q * TS);
    T* __restrict yt = ybuf.data();
    T* __restrict jt = jbuf.data();
    alignas(64) T acc[TS];
    for (int64_t s0 = 0; s0 < B; s0 += TS) {
        const int ns = (int)std::min<int64_t>(TS, B - s0);
        for (int64_t i = 0; i < q; ++i)
            for (int s = 0; s < TS; ++s)
                jt[i * TS + s] = s < ns ? act_slope_from_output(w[(s0 + s) * q + i], act) : T(0);
        for (int64_t i = q - 1; i >= 0; --i) {
            for (int s = 0; s < TS; ++s) acc[s] = s < ns ? g[(s0 + s) * q + i] : T(0);
            const T* __restrict col = D11T + i * q;  // D11[k, i] for k > i
            for (int64_t k = i + 1; k < q; ++k) {
                const T d = col[k];
                const T* __restrict yk = yt + k * TS;
#pragma GCC ivdep
                for (int s = 0; s < TS; ++s) acc[s] += d * yk[s];
            }
            T* __restrict yi = yt + i * TS;
            const T* __restrict ji = jt + i * TS;
            for (int s = 0; s < TS; ++s) yi[s] = ji[s] * acc[s];
        }
        for (int s = 0; s < ns; ++s)
            for (int64_t i = 0; i < q; ++i) y[(s0 + s) * q + i] = yt[i * TS + s];
    }
}

// One step of one REN instance. Packed row-major inputs:
//   Cin  (q x (n+m)) = [C1 D12],  bv (q),  D11 (q x q),
//   Cout ((n+p) x (n+q+m)) = [A B1 B2; C2 D21 D22],  bout (n+p) = [bx; by].
// work must hold 2(n+m)+q values. Writes out (n+p) = [x_next; y].
template <typename T>
void ren_step(int64_t n, int64_t q, int64_t m, int64_t p, const T* __restrict Cin,
              const T* __restrict bv, const T* __restrict D11, const T* __restrict Cout,
              const T* __restrict bout, const T* __restrict x, const T* __restrict u,
              T* __restrict out, T* __restrict work, int act) {
    T* __restrict z = work;  // z = [x; w; u]
    for (int64_t k = 0; k < n; ++k) z[k] = x[k];
    for (int64_t k = 0; k < m; ++k) z[n + q + k] = u[k];
    const int64_t nin = n + m;
    T* __restrict z_in = work + n + q + m;  // [x; u], contiguous for the input products
    for (int64_t k = 0; k < n; ++k) z_in[k] = x[k];
    for (int64_t k = 0; k < m; ++k) z_in[n + k] = u[k];
    for (int64_t i = 0; i < q; ++i) {
        const T* __restrict r = Cin + i * nin;
        // Reordered sums: results differ from a sequential sum by rounding only.
        const T v = bv[i] + dot(r, z_in, nin) + dot(D11 + i * q, z + n, i);
        z[n + i] = act_apply(v, act);
    }
    const int64_t nz = n + q + m;
    for (int64_t i = 0; i < n + p; ++i) {
        const T* __restrict r = Cout + i * nz;
        out[i] = bout[i] + dot(r, z, nz);
    }
}

// Two dot products sharing one operand: a[k] is loaded once for both (the matrix rows are the
// memory traffic of a step; the two instances' vectors stay in L1).
template <typename T>
inline void dot2(const T* __restrict a, const T* __restrict b0, const T* __restrict b1, int64_t len,
                 T& s0, T& s1) {
    // GCC vector extensions (any target): the auto-vectoriser leaves this two-output loop scalar.
    typedef T vec __attribute__((vector_size(32)));
    constexpr int W = 32 / sizeof(T);
    vec p0 = {}, p1 = {}, r0 = {}, r1 = {};
    int64_t k = 0;
    for (; k + 2 * W <= len; k += 2 * W) {
        vec a0, a1, x0, x1, y0, y1;
        std::memcpy(&a0, a + k, sizeof(vec));
        std::memcpy(&a1, a + k + W, sizeof(vec));
        std::memcpy(&x0, b0 + k, sizeof(vec));
        std::memcpy(&x1, b0 + k + W, sizeof(vec));
        std::memcpy(&y0, b1 + k, sizeof(vec));
        std::memcpy(&y1, b1 + k + W, sizeof(vec));
        p0 += a0 * x0;
        p1 += a1 * x1;
        r0 += a0 * y0;
        r1 += a1 * y1;
    }
    vec pv = p0 + p1, rv = r0 + r1;
    T u = T(0), v = T(0);
    for (int j = 0; j < W; ++j) {
        u += pv[j];
        v += rv[j];
    }
    for (; k < len; ++k) {
        u += a[k] * b0[k];
        v += a[k] * b1[k];
    }
    s0 = u;
    s1 = v;
}

// B instances of one REN in one call (x (B x n), u (B x m), out (B x (n+p)), work B x (2(n+m)+q)),
// row by row across the instances, two at a time: each matrix row is read once for a pair (the
// matrices, ~0.6 MB for NGTC's Q, do not fit in L1; a symmetrised Q runs 2). Measured for NGTC's Q, the
// kernel call alone, old and new builds interleaved in one process: two instances 25.4 us with one dot per
// instance, 18.6 us with dot2; one instance 13.2 us -> 11.7 us with the vector-extension dot.
template <typename T>
void ren_step_batch(int64_t B, int64_t n, int64_t q, int64_t m, int64_t p, const T* __restrict Cin,
                    const T* __restrict bv, const T* __restrict D11, const T* __restrict Cout,
                    const T* __restrict bout, const T* __restrict x, const T* __restrict u,
                    T* __restrict out, T* __restrict work, int act) {
    const int64_t nin = n + m, nz = n + q + m, nwork = 2 * (n + m) + q;
    for (int64_t b = 0; b < B; ++b) {
        T* __restrict z = work + b * nwork;       // [x; w; u]
        T* __restrict z_in = z + nz;              // [x; u]
        for (int64_t k = 0; k < n; ++k) z[k] = z_in[k] = x[b * n + k];
        for (int64_t k = 0; k < m; ++k) z[n + q + k] = z_in[n + k] = u[b * m + k];
    }
    int64_t b0 = 0;
    for (; b0 + 2 <= B; b0 += 2) {
        T* __restrict za = work + b0 * nwork;
        T* __restrict zb = za + nwork;
        for (int64_t i = 0; i < q; ++i) {
            T ia, ib, ta, tb;
            dot2(Cin + i * nin, za + nz, zb + nz, nin, ia, ib);
            dot2(D11 + i * q, za + n, zb + n, i, ta, tb);
            za[n + i] = act_apply(bv[i] + ia + ta, act);
            zb[n + i] = act_apply(bv[i] + ib + tb, act);
        }
        for (int64_t i = 0; i < n + p; ++i) {
            T ya, yb;
            dot2(Cout + i * nz, za, zb, nz, ya, yb);
            out[b0 * (n + p) + i] = bout[i] + ya;
            out[(b0 + 1) * (n + p) + i] = bout[i] + yb;
        }
    }
    if (b0 < B) {  // an odd instance left over: the single-instance step on its own work row
        T* __restrict z = work + b0 * nwork;
        for (int64_t i = 0; i < q; ++i)
            z[n + i] = act_apply(bv[i] + dot(Cin + i * nin, z + nz, nin) + dot(D11 + i * q, z + n, i), act);
        for (int64_t i = 0; i < n + p; ++i) out[b0 * (n + p) + i] = bout[i] + dot(Cout + i * nz, z, nz);
    }
}

}  // namespace

extern "C" {
int ren_kernel_abi_version() { return 3; }
void ren_eq_forward_f64(int64_t B, int64_t q, const double* D11, const double* b, double* w, int act) {
    eq_forward<double>(B, q, D11, b, w, act);
}
void ren_eq_forward_f32(int64_t B, int64_t q, const float* D11, const float* b, float* w, int act) {
    eq_forward<float>(B, q, D11, b, w, act);
}
void ren_eq_backward_f64(int64_t B, int64_t q, const double* D11T, const double* w, const double* g, double* y, int act) {
    eq_backward<double>(B, q, D11T, w, g, y, act);
}
void ren_eq_backward_f32(int64_t B, int64_t q, const float* D11T, const float* w, const float* g, float* y, int act) {
    eq_backward<float>(B, q, D11T, w, g, y, act);
}
void ren_step_f64(int64_t n, int64_t q, int64_t m, int64_t p, const double* Cin, const double* bv,
                  const double* D11, const double* Cout, const double* bout, const double* x,
                  const double* u, double* out, double* work, int act) {
    ren_step<double>(n, q, m, p, Cin, bv, D11, Cout, bout, x, u, out, work, act);
}
void ren_step_batch_f64(int64_t B, int64_t n, int64_t q, int64_t m, int64_t p, const double* Cin,
                        const double* bv, const double* D11, const double* Cout, const double* bout,
                        const double* x, const double* u, double* out, double* work, int act) {
    ren_step_batch<double>(B, n, q, m, p, Cin, bv, D11, Cout, bout, x, u, out, work, act);
}
// Weights, state and sums in float32: what a step reads halves (616 -> 308 KiB for NGTC's Q).
void ren_step_batch_f32(int64_t B, int64_t n, int64_t q, int64_t m, int64_t p, const float* Cin,
                        const float* bv, const float* D11, const float* Cout, const float* bout,
                        const float* x, const float* u, float* out, float* work, int act) {
    ren_step_batch<float>(B, n, q, m, p, Cin, bv, D11, Cout, bout, x, u, out, work, act);
}
}
