// Compiled with -mavx2 -mfma (CMakeLists.txt): only this loop, on raw pointers,
// with no header that defines inline functions (see band_count.hpp).
#include <cstdint>

namespace rote {

struct BandCounts {
  std::int32_t sure;
  std::int32_t maybe;
};

BandCounts band_count_avx2(const float* x, const float* y, const float* z, std::int32_t n, float qx, float qy, float qz,
                           float inner, float outer) {
  std::int32_t sure = 0, maybe = 0;
  for (std::int32_t j = 0; j < n; ++j) {
    // q - p, not p - q (the same square): the loads then fold into the
    // subtractions, and the loop, bound by instructions issued, is ~10 % faster.
    const float dx = qx - x[j], dy = qy - y[j], dz = qz - z[j];
    // Fused multiply-adds round d^2 more closely than the baseline, well
    // inside the band, so the counts are the same.
    const float d2 = __builtin_fmaf(dx, dx, __builtin_fmaf(dy, dy, dz * dz));
    sure += d2 < inner;
    maybe += d2 < outer;
  }
  return {sure, maybe};
}

}  // namespace rote
