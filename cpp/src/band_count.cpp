#include "rote/band_count.hpp"

#include <atomic>
#include <cstring>
#include <string>

#include "rote/common.hpp"

namespace rote {

BandCounts band_count_baseline(const float* x, const float* y, const float* z, std::int32_t n, float qx, float qy,
                               float qz, float inner, float outer) {
  std::int32_t sure = 0, maybe = 0;
  for (std::int32_t j = 0; j < n; ++j) {
    const float dx = qx - x[j], dy = qy - y[j], dz = qz - z[j];  // as band_count_avx2
    const float d2 = dx * dx + dy * dy + dz * dz;
    sure += d2 < inner;
    maybe += d2 < outer;
  }
  return {sure, maybe};
}

namespace {
bool cpu_has_avx2() {
#if defined(ROTE_AVX2_KERNEL)
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
  return false;
#endif
}

std::atomic<int> use_avx2{cpu_has_avx2() ? 1 : 0};
}  // namespace

BandCountFn band_count_kernel() {
#if defined(ROTE_AVX2_KERNEL)
  if (use_avx2.load(std::memory_order_relaxed)) return &band_count_avx2;
#endif
  return &band_count_baseline;
}

const char* band_count_kernel_name() { return use_avx2.load() ? "avx2" : "baseline"; }

void set_band_count_kernel(const char* name) {
  if (std::strcmp(name, "baseline") == 0) {
    use_avx2.store(0);
  } else if (std::strcmp(name, "avx2") == 0) {
    if (!cpu_has_avx2()) throw InvalidArgument("the avx2 count kernel needs an AVX2 CPU and an x86-64 build");
    use_avx2.store(1);
  } else {
    throw InvalidArgument(std::string("unknown count kernel ") + name + "; choose baseline or avx2");
  }
}

}  // namespace rote
