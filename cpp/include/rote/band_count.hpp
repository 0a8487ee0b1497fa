// The inner loop of every fixed-radius count: how many of n points lie
// within a squared radius of a query, decided in float32 with a band for
// the points whose rounding could go either way (CellIndex::count_range).
//
// Two builds of the same loop: the baseline one (SSE2, 4 lanes) and one
// compiled for AVX2 and FMA (8 lanes) in a file of its own, chosen once at start-up
// by the CPU's features. The AVX2 file holds nothing but this loop on raw
// pointers, so no inline function compiled for AVX2 can be picked by the
// linker for code that runs on a CPU without it.
#pragma once

#include <cstdint>

namespace rote {

struct BandCounts {
  std::int32_t sure;   // points with d^2 < inner
  std::int32_t maybe;  // points with d^2 < outer
};

using BandCountFn = BandCounts (*)(const float* x, const float* y, const float* z, std::int32_t n, float qx, float qy,
                                   float qz, float inner, float outer);

BandCounts band_count_baseline(const float* x, const float* y, const float* z, std::int32_t n, float qx, float qy,
                               float qz, float inner, float outer);
#if defined(ROTE_AVX2_KERNEL)
BandCounts band_count_avx2(const float* x, const float* y, const float* z, std::int32_t n, float qx, float qy, float qz,
                           float inner, float outer);
#endif

// The kernel in use: "avx2" where the CPU (AVX2 and FMA) and the build have it, else "baseline".
BandCountFn band_count_kernel();
const char* band_count_kernel_name();
// Selects a kernel by name (tests run both on one machine); throws
// InvalidArgument for an unknown name or one this CPU or build lacks.
void set_band_count_kernel(const char* name);

}  // namespace rote
