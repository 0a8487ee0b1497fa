// Persistency prior (PP-score, docs/method.md §2) of query points against T
// repeated traversals of the same place.
//
// The T traversals share one CellIndex (points stored cell by cell, traversal
// by traversal within a cell), so a query's 8 candidate cells are looked up
// once for all traversals, and its per-traversal counts are reduced to the
// entropy score in the same pass.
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

  int num_traversals() const { return index_.num_sets(); }
  double radius() const { return index_.radius(); }
  std::size_t memory_bytes() const { return index_.memory_bytes(); }
  std::int64_t num_points() const { return index_.num_points(); }

  // Row-major (n, T): neighbours of each query strictly within the radius.
  // With `traversals`, only those columns are counted (the others are 0):
  // a scan's own traversal, whose column the PP-score leaves out, costs nothing.
  void counts(const PointView& queries, std::int32_t* out, int num_threads = 0,
              const std::vector<int>* traversals = nullptr) const;
  // (n,): the PP-score of each query.
  void ppscore(const PointView& queries, float* out, int num_threads = 0) const;

 private:
  static const std::vector<PointView>& checked(const std::vector<PointView>& traversals);
  // Calls emit(row, counts) with the T counts of every query in the lattice
  // (only the `wanted` traversals counted, the others 0).
  template <typename Emit>
  void for_each_count(const PointView& queries, const std::vector<int>& wanted, int num_threads, Emit&& emit) const;
  std::vector<int> all_traversals() const;

  CellIndex index_;
};

}  // namespace rote
