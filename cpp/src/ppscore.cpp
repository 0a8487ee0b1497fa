#include "rote/ppscore.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <string>

namespace rote {

namespace {
// n log n for the small counts that make up nearly every neighbourhood.
constexpr int kTable = 1024;
const std::array<double, kTable>& nlogn_table() {
  static const std::array<double, kTable> table = [] {
    std::array<double, kTable> t{};
    for (int n = 1; n < kTable; ++n) t[n] = n * std::log(static_cast<double>(n));
    return t;
  }();
  return table;
}
}  // namespace

float entropy_score(const std::int32_t* counts, int num_traversals) {
  // H = log S - (1/S) sum n log n, with S the total count.
  const std::array<double, kTable>& table = nlogn_table();
  double total = 0.0, sum_nlogn = 0.0;
  int occupied = 0;
  for (int t = 0; t < num_traversals; ++t) {
    const std::int32_t n = counts[t];
    total += n;
    occupied += n > 0;
    if (n >= kTable) {
      sum_nlogn += n * std::log(static_cast<double>(n));
    } else {
      sum_nlogn += table[n];
    }
  }
  // Points in at most one traversal score exactly 0 (the formula above
  // leaves a rounding residue of ~1e-16 there, log S - S log S / S).
  if (occupied <= 1) return 0.0f;
  const double h = std::log(total) - sum_nlogn / total;
  const double tau = h / std::log(static_cast<double>(num_traversals));
  return static_cast<float>(std::clamp(tau, 0.0, 1.0));
}

const std::vector<PointView>& TraversalIndex::checked(const std::vector<PointView>& traversals) {
  if (traversals.size() < 2) {
    throw InvalidArgument("PP-scores need at least 2 traversals (log T is 0 for T < 2), got " +
                          std::to_string(traversals.size()));
  }
  if (traversals.size() > 65535) throw InvalidArgument("at most 65535 traversals are supported");
  return traversals;
}

TraversalIndex::TraversalIndex(const std::vector<PointView>& traversals, double radius, int num_threads)
    : index_(checked(traversals), radius, /*keep_indices=*/false, num_threads) {}

std::vector<int> TraversalIndex::all_traversals() const {
  std::vector<int> all(static_cast<std::size_t>(num_traversals()));
  for (int t = 0; t < num_traversals(); ++t) all[static_cast<std::size_t>(t)] = t;
  return all;
}

template <typename Emit>
void TraversalIndex::for_each_count(const PointView& queries, const std::vector<int>& wanted, int num_threads,
                                    Emit&& emit) const {
  const int T = num_traversals();
  index_.for_each_query(queries, num_threads,
                        [&](std::int64_t row, const float* q, const std::vector<FoundCell>& cells) {
                          std::int32_t counts[64];
                          std::vector<std::int32_t> heap;
                          std::int32_t* c = counts;
                          if (T > 64) {
                            heap.assign(T, 0);
                            c = heap.data();
                          }
                          std::fill(c, c + T, 0);
                          for (const FoundCell& cell : cells) {
                            if (!index_.may_reach(q, cell.cell)) continue;
                            for (const int t : wanted) c[t] += index_.count_in(q, cell.id, t);
                          }
                          emit(row, c);
                        });
}

void TraversalIndex::counts(const PointView& queries, std::int32_t* out, int num_threads,
                            const std::vector<int>* traversals) const {
  const int T = num_traversals();
  std::vector<int> wanted = traversals ? *traversals : all_traversals();
  for (const int t : wanted) {
    if (t < 0 || t >= T) {
      throw InvalidArgument("traversal " + std::to_string(t) + " is not one of the index's " + std::to_string(T));
    }
  }
  std::sort(wanted.begin(), wanted.end());
  wanted.erase(std::unique(wanted.begin(), wanted.end()), wanted.end());
  std::fill(out, out + queries.n * T, 0);
  for_each_count(queries, wanted, num_threads,
                 [&](std::int64_t row, const std::int32_t* c) { std::copy(c, c + T, out + row * T); });
}

void TraversalIndex::ppscore(const PointView& queries, float* out, int num_threads) const {
  const int T = num_traversals();
  std::fill(out, out + queries.n, 0.0f);
  for_each_count(queries, all_traversals(), num_threads,
                 [&](std::int64_t row, const std::int32_t* c) { out[row] = entropy_score(c, T); });
}

}  // namespace rote
