// tanh over a short array, for the equilibrium kernel's activations (csrc/equilibrium.cpp).
//
// Built on its own with -ffast-math -fopenmp-simd and linked with glibc's libmvec, GCC turns this loop into calls
// of libmvec's vector tanh (4 doubles or 8 floats per call; measured against long-double tanh over [-20, 20]:
// at most 1.3 ulp in float64, 0.53 in float32, and 3.6 / 1.0 ns per value against ~13 / ~3 for scalar tanh).
// fast-math touches nothing else: this file holds only the loop, and the kernel's sums are compiled without it.
// Where libmvec is missing the build falls back to compiling this file with the kernel's own flags: scalar tanh.
#include <cmath>

extern "C" void ren_tanh_f64(const double* __restrict in, double* __restrict out, int n) {
#pragma omp simd
    for (int i = 0; i < n; ++i) out[i] = std::tanh(in[i]);
}

extern "C" void ren_tanh_f32(const float* __restrict in, float* __restrict out, int n) {
#pragma omp simd
    for (int i = 0; i < n; ++i) out[i] = std::tanh(in[i]);
}
