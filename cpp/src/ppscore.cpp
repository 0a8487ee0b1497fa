#include "rote/ppscore.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <omp.h>

namespace rote {

float entropy_score(const std::int32_t* counts, int num_traversals) {
  // H = log S - (1/S) sum n log n, with S the total count.
  double total = 0.0, sum_nlogn = 0.0;
  for (int t = 0; t < num_traversals; ++t) {
    const double n = counts[t];
    total += n;
    if (n > 0.0) sum_nlogn += n * std::log(n);
  }
  if (total <= 0.0) return 0.0f;
  const double h = std::log(total) - sum_nlogn / total;
  const double tau = h / std::log(static_cast<double>(num_traversals));
  return static_cast<float>(std::clamp(tau, 0.0, 1.0));
}

TraversalIndex::TraversalIndex(const std::vector<PointView>& traversals, double radius, int num_threads) {
  if (traversals.size() < 2) {
    throw InvalidArgument("PP-scores need at least 2 traversals (log T is 0 for T < 2), got " +
                          std::to_string(traversals.size()));
  }
  if (traversals.size() > 65535) throw InvalidArgument("at most 65535 traversals are supported");
  if (!(radius > 0.0) || !std::isfinite(radius)) {
    throw InvalidArgument("radius must be a positive finite number, got " + std::to_string(radius));
  }
  std::array<double, 3> lo{std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity(),
                           std::numeric_limits<double>::infinity()};
  std::array<double, 3> hi{-lo[0], -lo[1], -lo[2]};
  bool any = false;
  for (const PointView& t : traversals) {
    if (t.n == 0) continue;
    std::array<double, 3> l, h;
    GridFrame::bounds(t, l, h);
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min(lo[a], l[a]);
      hi[a] = std::max(hi[a], h[a]);
    }
    any = true;
  }
  if (!any) lo = hi = {0.0, 0.0, 0.0};
  frame_ = GridFrame(radius, lo, hi);

  // Traversals are independent: build their grids in parallel.
  const int T = static_cast<int>(traversals.size());
  std::vector<RadiusGrid*> built(T, nullptr);
  std::exception_ptr error;
#pragma omp parallel for schedule(dynamic, 1) num_threads(resolve_threads(num_threads))
  for (int t = 0; t < T; ++t) {
    try {
      built[t] = new RadiusGrid(traversals[t], frame_, /*keep_indices=*/false, 1);
    } catch (...) {
#pragma omp critical(rote_traversal_error)
      error = std::current_exception();
    }
  }
  grids_.reserve(T);
  for (int t = 0; t < T; ++t) {
    if (built[t]) {
      grids_.push_back(std::move(*built[t]));
      delete built[t];
    }
  }
  if (error) std::rethrow_exception(error);
}

std::size_t TraversalIndex::memory_bytes() const {
  std::size_t total = 0;
  for (const RadiusGrid& g : grids_) total += g.memory_bytes();
  return total;
}

std::int64_t TraversalIndex::num_points() const {
  std::int64_t total = 0;
  for (const RadiusGrid& g : grids_) total += g.size();
  return total;
}

// Calls emit(i, counts) for every query i with its T per-traversal counts;
// queries outside the lattice have no neighbours and are not visited.
template <typename Emit>
void TraversalIndex::for_each_query(const PointView& queries, int num_threads, Emit&& emit) const {
  const QueryBlocks blocks = group_queries(queries, frame_, num_threads);
  const std::int64_t nruns = static_cast<std::int64_t>(blocks.cells.size());
  const int T = num_traversals();
#pragma omp parallel num_threads(resolve_threads(num_threads))
  {
    std::vector<std::vector<CellRange>> cells(T);
    std::vector<std::int32_t> counts(T);
#pragma omp for schedule(dynamic, 32)
    for (std::int64_t r = 0; r < nruns; ++r) {
      for (int t = 0; t < T; ++t) {
        cells[t].clear();
        grids_[t].neighbor_cells(blocks.cells[r], cells[t]);
      }
      for (std::int64_t k = blocks.runs[r]; k < blocks.runs[r + 1]; ++k) {
        const std::int64_t i = blocks.order[k];
        const float* q = queries[i];
        for (int t = 0; t < T; ++t) counts[t] = grids_[t].count_in(q, cells[t]);
        emit(i, counts.data());
      }
    }
  }
}

void TraversalIndex::counts(const PointView& queries, std::int32_t* out, int num_threads) const {
  const int T = num_traversals();
  std::fill(out, out + queries.n * T, 0);
  for_each_query(queries, num_threads,
                 [&](std::int64_t i, const std::int32_t* c) { std::copy(c, c + T, out + i * T); });
}

void TraversalIndex::ppscore(const PointView& queries, float* out, int num_threads) const {
  const int T = num_traversals();
  std::fill(out, out + queries.n, 0.0f);
  for_each_query(queries, num_threads,
                 [&](std::int64_t i, const std::int32_t* c) { out[i] = entropy_score(c, T); });
}

}  // namespace rote
