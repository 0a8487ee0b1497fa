// A KD-tree over a float32 cloud for variable-radius and k-nearest queries.
//
// Median splits on the widest axis down to small leaves; every node keeps its
// tight bounding box so that whole subtrees are pruned (no point can be near)
// or accepted (every point is near) without visiting their points. Distances
// are computed in double precision; radius tests are strict (< r).
#pragma once

#include <cstdint>
#include <vector>

#include "rote/common.hpp"

namespace rote {

class KDTree {
 public:
  explicit KDTree(const PointView& points, int leaf_size = 16, int num_threads = 0);

  std::int64_t size() const { return static_cast<std::int64_t>(original_.size()); }

  // radii points at one radius (per_query = false) or one per query.
  void count_radius(const PointView& queries, const double* radii, bool per_query, std::int32_t* out,
                    int num_threads = 0) const;
  NeighborLists search_radius(const PointView& queries, const double* radii, bool per_query, int num_threads = 0) const;
  // The k nearest points of each query, nearest first (ties: lower index
  // first), as (n, k) row-major arrays; -1 and +inf pad when k > size().
  void knn(const PointView& queries, int k, std::int64_t* indices, double* distances, int num_threads = 0) const;

  std::size_t memory_bytes() const;

 private:
  struct Node {
    float lo[3];
    float hi[3];
    std::int32_t begin, end;   // stored points of the subtree
    std::int32_t left, right;  // children, -1 for a leaf
  };
  std::int32_t build(std::int32_t begin, std::int32_t end, int depth_budget);
  double min_dist2(const Node& n, const float* q) const;
  double max_dist2(const Node& n, const float* q) const;
  template <typename Visit>
  void visit_radius(const float* q, double r2, Visit&& visit_point, std::int32_t* whole_count) const;

  int leaf_size_;
  std::vector<float> xyz_;              // points in tree order
  std::vector<std::int32_t> original_;  // original index of each stored point
  std::vector<Node> nodes_;
};

}  // namespace rote
