// Persistency prior (PP-score, SPEC section 2) of query points against T
// repeated traversals of the same place.
//
// One RadiusGrid per traversal, all on one shared lattice, so that a block of
// queries in one cell looks up its 27 neighbour cells once per traversal. The
// per-traversal counts of a query are reduced to its entropy score in the
// same pass, without materialising the (N, T) count matrix.
#pragma once

#include <cstdint>
#include <vector>

#include "rote/common.hpp"
#include "rote/radius_grid.hpp"

namespace rote {

// tau = H(counts / sum) / log(T), natural logs; 0 when every count is 0.
float entropy_score(const std::int32_t* counts, int num_traversals);

class TraversalIndex {
 public:
  // Traversals may be empty (their counts are 0); there must be at least two.
  TraversalIndex(const std::vector<PointView>& traversals, double radius, int num_threads = 0);

  int num_traversals() const { return static_cast<int>(grids_.size()); }
  double radius() const { return frame_.radius(); }
  std::size_t memory_bytes() const;
  std::int64_t num_points() const;

  // Row-major (n, T): neighbours of each query strictly within the radius.
  void counts(const PointView& queries, std::int32_t* out, int num_threads = 0) const;
  // (n,): the PP-score of each query.
  void ppscore(const PointView& queries, float* out, int num_threads = 0) const;

 private:
  template <typename Emit>
  void for_each_query(const PointView& queries, int num_threads, Emit&& emit) const;

  GridFrame frame_;
  std::vector<RadiusGrid> grids_;
};

}  // namespace rote
