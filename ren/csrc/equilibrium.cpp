// Acyclic equilibrium layer of a REN, forward and implicit backward, plus a whole
// step of one or two instances for deployment (ren_step_batch, blocked; below).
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

extern "C" void ren_tanh_f64(const double* in, double* out, int n);   // csrc/vtanh.cpp
extern "C" void ren_tanh_f32(const float* in, float* out, int n);

namespace {

inline void tanh_array(const double* in, double* out, int n) { ren_tanh_f64(in, out, n); }
inline void tanh_array(const float* in, float* out, int n) { ren_tanh_f32(in, out, n); }

template <typename T> inline T act_apply(T v, int act) {
    if (act == 0) return std::tanh(v);
    if (act == 1) return v > T(0) ? v : T(0);
    return v;
}

// out = sigma(in) over a tile: tanh in vector calls (vtanh.cpp), the others as act_apply
template <typename T> inline void act_tile(const T* in, T* out, int n, int act) {
    if (act == 0) {
        tanh_array(in, out, n);
        return;
    }
    for (int s = 0; s < n; ++s) out[s] = act_apply(in[s], act);
}

// sigma'(v) written in terms of w = sigma(v), so the backward needs only the saved output.
template <typename T> inline T act_slope_from_output(T w, int act) {
    if (act == 0) return T(1) - w * w;
    if (act == 1) return w > T(0) ? T(1) : T(0);
    return T(1);
}

template <typename T> constexpr int tile_size() { return 64 / (int)sizeof(T) * 2; }  // 16 doubles, 32 floats

// The former forward, one neuron per pass: kept for benchmarks/bench_ren.py's ratio and the agreement test.
template <typename T>
void eq_forward_rowwise(int64_t B, int64_t q, const T* __restrict D11, const T* __restrict b,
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

// Two neurons per pass: rows i and i+1 accumulate their sums over j < i together, so each load of w_j feeds
// two rows and eight independent vector chains (four in the row-wise loop, which is latency-bound: a tile of 16
// doubles is four AVX2 vectors); row i+1 then adds D11[i+1, i] w_i once w_i is known. Each sum keeps the j
// order, so the two agree to rounding (the compiler contracts multiply-adds differently: 10^-15 apart; bit for
// bit with contraction off). Its speed against the row-wise kernel: benchmarks/bench_ren.py, part 3.
template <typename T>
void eq_forward(int64_t B, int64_t q, const T* __restrict D11, const T* __restrict b,
                T* __restrict w, int act) {
    constexpr int TS = tile_size<T>();
    typedef T vec __attribute__((vector_size(32)));
    constexpr int W = 32 / (int)sizeof(T);
    static_assert(TS == 4 * W, "a tile is four vectors");
    std::vector<T> buf((size_t)q * TS);
    T* __restrict wt = buf.data();
    alignas(64) T pa[TS], pc[TS];
    for (int64_t s0 = 0; s0 < B; s0 += TS) {
        const int ns = (int)std::min<int64_t>(TS, B - s0);
        for (int64_t i = 0; i < q; i += 2) {
            const bool two = i + 1 < q;
            for (int s = 0; s < TS; ++s) {
                pa[s] = s < ns ? b[(s0 + s) * q + i] : T(0);
                pc[s] = (two && s < ns) ? b[(s0 + s) * q + i + 1] : T(0);
            }
            vec a0, a1, a2, a3, c0, c1, c2, c3;
            std::memcpy(&a0, pa, sizeof(vec)); std::memcpy(&a1, pa + W, sizeof(vec));
            std::memcpy(&a2, pa + 2 * W, sizeof(vec)); std::memcpy(&a3, pa + 3 * W, sizeof(vec));
            std::memcpy(&c0, pc, sizeof(vec)); std::memcpy(&c1, pc + W, sizeof(vec));
            std::memcpy(&c2, pc + 2 * W, sizeof(vec)); std::memcpy(&c3, pc + 3 * W, sizeof(vec));
            const T* __restrict ra = D11 + i * q;
            const T* __restrict rc = D11 + (two ? i + 1 : i) * q;   // the last odd row: row i again, unused
            for (int64_t j = 0; j < i; ++j) {
                const T* __restrict wj = wt + j * TS;
                vec x0, x1, x2, x3;
                std::memcpy(&x0, wj, sizeof(vec)); std::memcpy(&x1, wj + W, sizeof(vec));
                std::memcpy(&x2, wj + 2 * W, sizeof(vec)); std::memcpy(&x3, wj + 3 * W, sizeof(vec));
                const T da = ra[j], dc = rc[j];
                a0 += da * x0; a1 += da * x1; a2 += da * x2; a3 += da * x3;
                c0 += dc * x0; c1 += dc * x1; c2 += dc * x2; c3 += dc * x3;
            }
            std::memcpy(pa, &a0, sizeof(vec)); std::memcpy(pa + W, &a1, sizeof(vec));
            std::memcpy(pa + 2 * W, &a2, sizeof(vec)); std::memcpy(pa + 3 * W, &a3, sizeof(vec));
            T* __restrict wi = wt + i * TS;
            act_tile(pa, wi, TS, act);
            if (two) {
                std::memcpy(pc, &c0, sizeof(vec)); std::memcpy(pc + W, &c1, sizeof(vec));
                std::memcpy(pc + 2 * W, &c2, sizeof(vec)); std::memcpy(pc + 3 * W, &c3, sizeof(vec));
                const T d = rc[i];
                for (int s = 0; s < TS; ++s) pc[s] += d * wi[s];
                act_tile(pc, wt + (i + 1) * TS, TS, act);
            }
        }
        for (int s = 0; s < ns; ++s)
            for (int64_t k = 0; k < q; ++k) w[(s0 + s) * q + k] = wt[k * TS + s];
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

// Deployment step: NI instances of one REN (NI = 1 or 2; a symmetrised Q runs two), each matrix element loaded
// once for all of them. Inputs, row-major:
//   Cin  (q x (n+m)) = [C1 D12],  bv (q),  D11p = D11's strict lower triangle packed by pack_d11 (below),
//   Cout ((n+p) x (n+q+m)) = [A B1 B2; C2 D21 D22],  bout (n+p) = [bx; by].
// work: NI x step_work_size(n, q, m) values. Writes out (NI x (n+p)) = [x_next; y].
//
// Why blocked and right-looking: a row-by-row dot w_i = sigma(v_i + D11[i, :i] w) puts a whole reduction and
// an activation on the critical path of every neuron (256 in a row for NGTC's Q). Here the neurons go in
// blocks of KB: inside a block the chain is KB short dots and activations; once a block is known, its
// contribution D11[rest, block] w_block is added to every later neuron's accumulator, as vector work that no
// activation waits on.
constexpr int KB = 8;

template <typename T> constexpr int vec_width() { return 32 / (int)sizeof(T); }
inline int64_t round_up(int64_t v, int64_t w) { return (v + w - 1) / w * w; }

// Packed D11: for each block of kb = min(KB, q - s) rows starting at s,
//   tri (kb x kb): tri[r*kb + c] = D11[s+r, s+c] for c < r, else 0;
//   panel, rest = q - s - kb rows below it padded to a multiple of the vector width W, chunk-major:
//   panel[(j / W)*kb*W + c*W + j % W] = D11[s+kb+j, s+c] (0 where j >= rest): one contiguous stream.
template <typename T> int64_t packed_d11_size(int64_t q) {
    constexpr int W = vec_width<T>();
    int64_t size = 0;
    for (int64_t s = 0; s < q; s += KB) {
        const int64_t kb = std::min<int64_t>(KB, q - s);
        size += kb * kb + round_up(q - s - kb, W) * kb;
    }
    return size;
}

template <typename T> void pack_d11(int64_t q, const T* __restrict D11, T* __restrict out) {
    constexpr int W = vec_width<T>();
    for (int64_t s = 0; s < q; s += KB) {
        const int64_t kb = std::min<int64_t>(KB, q - s), rest = q - s - kb, rest_pad = round_up(rest, W);
        for (int64_t r = 0; r < kb; ++r)
            for (int64_t c = 0; c < kb; ++c) *out++ = c < r ? D11[(s + r) * q + s + c] : T(0);
        for (int64_t j0 = 0; j0 < rest_pad; j0 += W)
            for (int64_t c = 0; c < kb; ++c)
                for (int64_t l = 0; l < W; ++l) {
                    const int64_t j = j0 + l;
                    *out++ = j < rest ? D11[(s + kb + j) * q + s + c] : T(0);
                }
    }
}

template <typename T> int64_t step_work_size(int64_t n, int64_t q, int64_t m) {
    return (n + q + m) + (n + m) + round_up(q, vec_width<T>()) + vec_width<T>();  // z, z_in, accumulators
}

// NI dot products sharing one operand a (loaded once): s[k] = a . b[k].
template <typename T, int NI>
inline void dot_multi(const T* __restrict a, const T* const* b, int64_t len, T* s) {
    typedef T vec __attribute__((vector_size(32)));
    constexpr int W = vec_width<T>();
    vec p0[NI] = {}, p1[NI] = {};
    int64_t k = 0;
    for (; k + 2 * W <= len; k += 2 * W) {
        vec a0, a1;
        std::memcpy(&a0, a + k, sizeof(vec));
        std::memcpy(&a1, a + k + W, sizeof(vec));
        for (int i = 0; i < NI; ++i) {
            vec x0, x1;
            std::memcpy(&x0, b[i] + k, sizeof(vec));
            std::memcpy(&x1, b[i] + k + W, sizeof(vec));
            p0[i] += a0 * x0;
            p1[i] += a1 * x1;
        }
    }
    T tail[NI] = {};
    for (; k < len; ++k)
        for (int i = 0; i < NI; ++i) tail[i] += a[k] * b[i][k];
    for (int i = 0; i < NI; ++i) {
        vec pv = p0[i] + p1[i];
        T u = tail[i];
        for (int j = 0; j < W; ++j) u += pv[j];
        s[i] = u;
    }
}

template <typename T, int NI>
void ren_step_blocked(int64_t n, int64_t q, int64_t m, int64_t p, const T* __restrict Cin,
                      const T* __restrict bv, const T* __restrict D11p, const T* __restrict Cout,
                      const T* __restrict bout, const T* __restrict x, const T* __restrict u,
                      T* __restrict out, T* __restrict work, int act) {
    typedef T vec __attribute__((vector_size(32)));
    constexpr int W = vec_width<T>();
    const int64_t nin = n + m, nz = n + q + m, nwork = step_work_size<T>(n, q, m);
    T* z[NI];      // [x; w; u]
    T* z_in[NI];   // [x; u], contiguous for the input products
    T* acc[NI];    // v_i + the contributions of the blocks already known
    for (int b = 0; b < NI; ++b) {
        z[b] = work + b * nwork;
        z_in[b] = z[b] + nz;
        acc[b] = z_in[b] + nin;
        for (int64_t k = 0; k < n; ++k) z[b][k] = z_in[b][k] = x[b * n + k];
        for (int64_t k = 0; k < m; ++k) z[b][n + q + k] = z_in[b][n + k] = u[b * m + k];
    }
    for (int64_t i = 0; i < q; ++i) {
        T s[NI];
        dot_multi<T, NI>(Cin + i * nin, z_in, nin, s);
        for (int b = 0; b < NI; ++b) acc[b][i] = bv[i] + s[b];
    }
    const T* __restrict blk = D11p;
    for (int64_t s0 = 0; s0 < q; s0 += KB) {
        const int64_t kb = std::min<int64_t>(KB, q - s0), rest_pad = round_up(q - s0 - kb, W);
        const T* __restrict tri = blk;
        const T* __restrict panel = blk + kb * kb;
        for (int64_t r = 0; r < kb; ++r)
            for (int b = 0; b < NI; ++b) {
                const T* __restrict w = z[b] + n + s0;
                T v = acc[b][s0 + r];
                for (int64_t c = 0; c < r; ++c) v += tri[r * kb + c] * w[c];
                z[b][n + s0 + r] = act_apply(v, act);
            }
        T wb[NI][KB];
        for (int b = 0; b < NI; ++b)
            for (int64_t c = 0; c < kb; ++c) wb[b][c] = z[b][n + s0 + c];
        T* a0[NI];
        for (int b = 0; b < NI; ++b) a0[b] = acc[b] + s0 + kb;
        for (int64_t j0 = 0; j0 < rest_pad; j0 += W) {
            const T* __restrict pc = panel + j0 * kb;
            vec va[NI];
            for (int b = 0; b < NI; ++b) std::memcpy(&va[b], a0[b] + j0, sizeof(vec));
            for (int64_t c = 0; c < kb; ++c) {
                vec pv;
                std::memcpy(&pv, pc + c * W, sizeof(vec));
                for (int b = 0; b < NI; ++b) va[b] += pv * wb[b][c];
            }
            for (int b = 0; b < NI; ++b) std::memcpy(a0[b] + j0, &va[b], sizeof(vec));
        }
        blk += kb * kb + rest_pad * kb;
    }
    for (int64_t i = 0; i < n + p; ++i) {
        T s[NI];
        dot_multi<T, NI>(Cout + i * nz, z, nz, s);
        for (int b = 0; b < NI; ++b) out[b * (n + p) + i] = bout[i] + s[b];
    }
}

// B instances: pairs (each matrix element read once for two), then an odd one on its own.
template <typename T>
void ren_step_batch(int64_t B, int64_t n, int64_t q, int64_t m, int64_t p, const T* Cin, const T* bv,
                    const T* D11p, const T* Cout, const T* bout, const T* x, const T* u, T* out, T* work, int act) {
    const int64_t nwork = step_work_size<T>(n, q, m);
    int64_t b = 0;
    for (; b + 2 <= B; b += 2)
        ren_step_blocked<T, 2>(n, q, m, p, Cin, bv, D11p, Cout, bout, x + b * n, u + b * m, out + b * (n + p),
                               work + b * nwork, act);
    if (b < B)
        ren_step_blocked<T, 1>(n, q, m, p, Cin, bv, D11p, Cout, bout, x + b * n, u + b * m, out + b * (n + p),
                               work + b * nwork, act);
}

}  // namespace

extern "C" {
int ren_kernel_abi_version() { return 5; }
void ren_eq_forward_f64(int64_t B, int64_t q, const double* D11, const double* b, double* w, int act) {
    eq_forward<double>(B, q, D11, b, w, act);
}
void ren_eq_forward_f32(int64_t B, int64_t q, const float* D11, const float* b, float* w, int act) {
    eq_forward<float>(B, q, D11, b, w, act);
}
void ren_eq_forward_rowwise_f64(int64_t B, int64_t q, const double* D11, const double* b, double* w, int act) {
    eq_forward_rowwise<double>(B, q, D11, b, w, act);
}
void ren_eq_forward_rowwise_f32(int64_t B, int64_t q, const float* D11, const float* b, float* w, int act) {
    eq_forward_rowwise<float>(B, q, D11, b, w, act);
}
void ren_eq_backward_f64(int64_t B, int64_t q, const double* D11T, const double* w, const double* g, double* y, int act) {
    eq_backward<double>(B, q, D11T, w, g, y, act);
}
void ren_eq_backward_f32(int64_t B, int64_t q, const float* D11T, const float* w, const float* g, float* y, int act) {
    eq_backward<float>(B, q, D11T, w, g, y, act);
}
int64_t ren_packed_d11_size_f64(int64_t q) { return packed_d11_size<double>(q); }
int64_t ren_packed_d11_size_f32(int64_t q) { return packed_d11_size<float>(q); }
void ren_pack_d11_f64(int64_t q, const double* D11, double* out) { pack_d11<double>(q, D11, out); }
void ren_pack_d11_f32(int64_t q, const float* D11, float* out) { pack_d11<float>(q, D11, out); }
int64_t ren_step_work_size_f64(int64_t n, int64_t q, int64_t m) { return step_work_size<double>(n, q, m); }
int64_t ren_step_work_size_f32(int64_t n, int64_t q, int64_t m) { return step_work_size<float>(n, q, m); }
// ren_step_batch with its 15 arguments in one int64 array (B, n, q, m, p, the nine addresses, act): a ctypes
// call converts each argument anew (measured ~4 us for 15, against ~2 us for one pre-converted pointer).
// float32: weights, state and sums in float32; what a step reads halves (616 -> 308 KiB for NGTC's Q).
void ren_step_batch_packed_f64(const int64_t* a) {
    ren_step_batch<double>(a[0], a[1], a[2], a[3], a[4], (const double*)a[5], (const double*)a[6],
                           (const double*)a[7], (const double*)a[8], (const double*)a[9], (const double*)a[10],
                           (const double*)a[11], (double*)a[12], (double*)a[13], (int)a[14]);
}
void ren_step_batch_packed_f32(const int64_t* a) {
    ren_step_batch<float>(a[0], a[1], a[2], a[3], a[4], (const float*)a[5], (const float*)a[6],
                          (const float*)a[7], (const float*)a[8], (const float*)a[9], (const float*)a[10],
                          (const float*)a[11], (float*)a[12], (float*)a[13], (int)a[14]);
}
}
