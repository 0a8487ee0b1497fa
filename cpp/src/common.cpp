#include "rote/common.hpp"

#include <omp.h>

#include <algorithm>
#include <cmath>

namespace rote {

int resolve_threads(int requested) { return requested > 0 ? requested : omp_get_max_threads(); }

int threads_for(double work, int requested) { return work < 2.0e5 ? 1 : resolve_threads(requested); }

NeighborLists flatten(std::vector<std::vector<std::int64_t>>&& lists, int num_threads) {
  const std::int64_t n = static_cast<std::int64_t>(lists.size());
  NeighborLists result;
  result.offsets.resize(static_cast<std::size_t>(n) + 1, 0);
  for (std::int64_t i = 0; i < n; ++i) {
    result.offsets[i + 1] = result.offsets[i] + static_cast<std::int64_t>(lists[i].size());
  }
  result.indices.resize(static_cast<std::size_t>(result.offsets.back()));
#pragma omp parallel for schedule(static) num_threads(resolve_threads(num_threads))
  for (std::int64_t i = 0; i < n; ++i) {
    std::copy(lists[i].begin(), lists[i].end(), result.indices.begin() + result.offsets[i]);
    std::vector<std::int64_t>().swap(lists[i]);
  }
  return result;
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
