#include "rote/common.hpp"

#include <cmath>
#include <omp.h>

namespace rote {

int resolve_threads(int requested) {
  return requested > 0 ? requested : omp_get_max_threads();
}

void check_finite(const PointView& points, const std::string& what) {
  std::int64_t first_bad = -1;
#pragma omp parallel for reduction(max : first_bad) schedule(static)
  for (std::int64_t i = 0; i < points.n; ++i) {
    const float* p = points[i];
    if (!(std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2]))) {
      first_bad = std::max(first_bad, i);
    }
  }
  if (first_bad >= 0) {
    throw InvalidArgument(what + " contains non-finite coordinates (NaN or inf), e.g. at row " +
                          std::to_string(first_bad));
  }
}

}  // namespace rote
