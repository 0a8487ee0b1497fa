// Shared small types of the rote C++ core: point views, thread counts, errors.
#pragma once

#include <cstddef>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

namespace rote {

// A read-only view of an (n, stride) row-major float32 array whose first
// three columns are x, y, z. Extra columns (intensity, ...) are skipped.
struct PointView {
  const float* data = nullptr;
  std::int64_t n = 0;
  std::int64_t stride = 3;

  const float* operator[](std::int64_t i) const { return data + i * stride; }
};

// Indices grouped per query, compressed-sparse-row style: the neighbours of
// query i are indices[offsets[i] .. offsets[i + 1]).
struct NeighborLists {
  std::vector<std::int64_t> offsets;
  std::vector<std::int64_t> indices;
};

// Per-query lists to the CSR form (parallel copy).
NeighborLists flatten(std::vector<std::vector<std::int64_t>>&& lists, int num_threads);

// Invalid input reaching the core. The bindings translate it to ValueError.
class InvalidArgument : public std::invalid_argument {
 public:
  using std::invalid_argument::invalid_argument;
};

// Number of OpenMP threads to use: `requested` if positive, else all cores.
int resolve_threads(int requested);

// Threads for a loop of about `work` elementary steps (distance tests, point
// visits): a parallel region costs microseconds on an idle machine but up to
// a scheduler time slice on a busy one, so work of well under a millisecond
// (2e5 steps) runs on the calling thread.
int threads_for(double work, int requested);

// Throws InvalidArgument naming `what` if any coordinate is NaN or infinite.
void check_finite(const PointView& points, const std::string& what);

}  // namespace rote
