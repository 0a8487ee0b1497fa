#include "rote/kdtree.hpp"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <queue>
#include <utility>

namespace rote {

namespace {
inline double dist2(const float* p, const float* q) {
  const double dx = static_cast<double>(p[0]) - q[0];
  const double dy = static_cast<double>(p[1]) - q[1];
  const double dz = static_cast<double>(p[2]) - q[2];
  return dx * dx + dy * dy + dz * dz;
}
}  // namespace

KDTree::KDTree(const PointView& points, int leaf_size, int num_threads) : leaf_size_(leaf_size) {
  if (leaf_size < 1) throw InvalidArgument("leaf_size must be at least 1");
  if (points.n > std::numeric_limits<std::int32_t>::max() / 2) {
    throw InvalidArgument("a KDTree holds at most 2^30 points, got " + std::to_string(points.n));
  }
  const std::int32_t n = static_cast<std::int32_t>(points.n);
  original_.resize(n);
  std::iota(original_.begin(), original_.end(), 0);
  xyz_.resize(static_cast<std::size_t>(n) * 3);
  // Build on a copy in the original order, then permute by original_.
  for (std::int32_t i = 0; i < n; ++i) {
    const float* p = points[i];
    xyz_[3 * i] = p[0];
    xyz_[3 * i + 1] = p[1];
    xyz_[3 * i + 2] = p[2];
  }
  nodes_.reserve(static_cast<std::size_t>(2 * (n / leaf_size + 1)) + 1);
  if (n == 0) return;
  // Subtrees below the top levels are built by OpenMP tasks into separate
  // node lists and appended; the top levels are built sequentially.
  const int threads = resolve_threads(num_threads);
  int budget = 0;
  while ((1 << budget) < 4 * threads && budget < 12) ++budget;
#pragma omp parallel num_threads(threads)
#pragma omp single
  build(0, n, threads > 1 ? budget : 0);
  // Reorder the stored points to tree order for locality.
  std::vector<float> sorted(xyz_.size());
  for (std::int32_t s = 0; s < n; ++s) {
    const std::int32_t i = original_[s];
    sorted[3 * s] = points[i][0];
    sorted[3 * s + 1] = points[i][1];
    sorted[3 * s + 2] = points[i][2];
  }
  xyz_.swap(sorted);
}

// Builds the subtree over original_[begin, end), whose coordinates are read
// from xyz_ in original order. Returns the node id.
std::int32_t KDTree::build(std::int32_t begin, std::int32_t end, int depth_budget) {
  Node node{};
  for (int a = 0; a < 3; ++a) {
    node.lo[a] = std::numeric_limits<float>::infinity();
    node.hi[a] = -std::numeric_limits<float>::infinity();
  }
  for (std::int32_t s = begin; s < end; ++s) {
    const float* p = &xyz_[3 * static_cast<std::size_t>(original_[s])];
    for (int a = 0; a < 3; ++a) {
      node.lo[a] = std::min(node.lo[a], p[a]);
      node.hi[a] = std::max(node.hi[a], p[a]);
    }
  }
  node.begin = begin;
  node.end = end;
  node.left = node.right = -1;
  std::int32_t id;
#pragma omp critical(rote_kdtree_nodes)
  {
    id = static_cast<std::int32_t>(nodes_.size());
    nodes_.push_back(node);
  }
  const float extent[3] = {node.hi[0] - node.lo[0], node.hi[1] - node.lo[1], node.hi[2] - node.lo[2]};
  if (end - begin <= leaf_size_ || std::max({extent[0], extent[1], extent[2]}) <= 0.0f) return id;
  const int axis = extent[0] >= extent[1] ? (extent[0] >= extent[2] ? 0 : 2) : (extent[1] >= extent[2] ? 1 : 2);
  const std::int32_t mid = begin + (end - begin) / 2;
  std::nth_element(original_.begin() + begin, original_.begin() + mid, original_.begin() + end,
                   [&](std::int32_t a, std::int32_t b) {
                     const float va = xyz_[3 * static_cast<std::size_t>(a) + axis];
                     const float vb = xyz_[3 * static_cast<std::size_t>(b) + axis];
                     return va < vb || (va == vb && a < b);
                   });
  std::int32_t left, right;
  if (depth_budget > 0) {
#pragma omp task shared(left)
    left = build(begin, mid, depth_budget - 1);
#pragma omp task shared(right)
    right = build(mid, end, depth_budget - 1);
#pragma omp taskwait
  } else {
    left = build(begin, mid, 0);
    right = build(mid, end, 0);
  }
#pragma omp critical(rote_kdtree_nodes)
  {
    nodes_[id].left = left;
    nodes_[id].right = right;
  }
  return id;
}

double KDTree::min_dist2(const Node& n, const float* q) const {
  double d2 = 0.0;
  for (int a = 0; a < 3; ++a) {
    const double x = q[a];
    const double d = x < n.lo[a] ? n.lo[a] - x : (x > n.hi[a] ? x - n.hi[a] : 0.0);
    d2 += d * d;
  }
  return d2;
}

double KDTree::max_dist2(const Node& n, const float* q) const {
  double d2 = 0.0;
  for (int a = 0; a < 3; ++a) {
    const double d =
        std::max(std::abs(static_cast<double>(n.lo[a]) - q[a]), std::abs(static_cast<double>(n.hi[a]) - q[a]));
    d2 += d * d;
  }
  return d2;
}

// Visits the points strictly within sqrt(r2) of q. If whole_count is given,
// subtrees entirely inside are counted into it instead of visited.
template <typename Visit>
void KDTree::visit_radius(const float* q, double r2, Visit&& visit_point, std::int32_t* whole_count) const {
  if (nodes_.empty()) return;
  std::int32_t stack[128];
  int top = 0;
  stack[top++] = 0;
  while (top > 0) {
    const Node& n = nodes_[stack[--top]];
    // The corner test and the point test round identically (monotone), so
    // these shortcuts agree exactly with testing each point.
    if (min_dist2(n, q) >= r2) continue;
    if (whole_count && max_dist2(n, q) < r2) {
      *whole_count += n.end - n.begin;
      continue;
    }
    if (n.left < 0) {
      for (std::int32_t s = n.begin; s < n.end; ++s) {
        if (dist2(&xyz_[3 * static_cast<std::size_t>(s)], q) < r2) visit_point(s);
      }
      continue;
    }
    stack[top++] = n.left;
    stack[top++] = n.right;
  }
}

void KDTree::count_radius(const PointView& queries, const double* radii, bool per_query, std::int32_t* out,
                          int num_threads) const {
  for (std::int64_t i = 0; i < (per_query ? queries.n : 1); ++i) {
    if (!(radii[i] >= 0.0) || !std::isfinite(radii[i])) {
      throw InvalidArgument("radii must be finite and non-negative");
    }
  }
#pragma omp parallel for schedule(dynamic, 256) num_threads(resolve_threads(num_threads))
  for (std::int64_t i = 0; i < queries.n; ++i) {
    const double r = per_query ? radii[i] : radii[0];
    std::int32_t c = 0;
    visit_radius(queries[i], r * r, [&](std::int32_t) { ++c; }, &c);
    out[i] = c;
  }
}

NeighborLists KDTree::search_radius(const PointView& queries, const double* radii, bool per_query,
                                    int num_threads) const {
  for (std::int64_t i = 0; i < (per_query ? queries.n : 1); ++i) {
    if (!(radii[i] >= 0.0) || !std::isfinite(radii[i])) {
      throw InvalidArgument("radii must be finite and non-negative");
    }
  }
  std::vector<std::vector<std::int64_t>> found(static_cast<std::size_t>(queries.n));
#pragma omp parallel for schedule(dynamic, 256) num_threads(resolve_threads(num_threads))
  for (std::int64_t i = 0; i < queries.n; ++i) {
    const double r = per_query ? radii[i] : radii[0];
    std::vector<std::int64_t>& list = found[i];
    visit_radius(queries[i], r * r, [&](std::int32_t s) { list.push_back(original_[s]); }, nullptr);
    std::sort(list.begin(), list.end());
  }
  return flatten(std::move(found), num_threads);
}

void KDTree::knn(const PointView& queries, int k, std::int64_t* indices, double* distances, int num_threads) const {
  if (k < 1) throw InvalidArgument("k must be at least 1");
  using Entry = std::pair<double, std::int32_t>;  // (squared distance, original index)
#pragma omp parallel for schedule(dynamic, 256) num_threads(resolve_threads(num_threads))
  for (std::int64_t i = 0; i < queries.n; ++i) {
    const float* q = queries[i];
    // Max-heap of the best k so far; pair ordering breaks distance ties by index.
    std::priority_queue<Entry> best;
    std::vector<std::pair<double, std::int32_t>> stack;
    if (!nodes_.empty()) stack.emplace_back(0.0, 0);
    while (!stack.empty()) {
      const auto [bound, id] = stack.back();
      stack.pop_back();
      if (static_cast<int>(best.size()) == k && bound > best.top().first) continue;
      const Node& n = nodes_[id];
      if (n.left < 0) {
        for (std::int32_t s = n.begin; s < n.end; ++s) {
          const Entry e{dist2(&xyz_[3 * static_cast<std::size_t>(s)], q), original_[s]};
          if (static_cast<int>(best.size()) < k) {
            best.push(e);
          } else if (e < best.top()) {
            best.pop();
            best.push(e);
          }
        }
        continue;
      }
      const double dl = min_dist2(nodes_[n.left], q);
      const double dr = min_dist2(nodes_[n.right], q);
      // Push the farther child first so the nearer one is explored first.
      if (dl <= dr) {
        stack.emplace_back(dr, n.right);
        stack.emplace_back(dl, n.left);
      } else {
        stack.emplace_back(dl, n.left);
        stack.emplace_back(dr, n.right);
      }
    }
    std::int64_t* out_i = indices + i * k;
    double* out_d = distances + i * k;
    for (int j = static_cast<int>(best.size()); j < k; ++j) {
      out_i[j] = -1;
      out_d[j] = std::numeric_limits<double>::infinity();
    }
    for (int j = static_cast<int>(best.size()) - 1; j >= 0; --j) {
      out_i[j] = best.top().second;
      out_d[j] = std::sqrt(best.top().first);
      best.pop();
    }
  }
}

std::size_t KDTree::memory_bytes() const {
  return xyz_.capacity() * sizeof(float) + original_.capacity() * sizeof(std::int32_t) +
         nodes_.capacity() * sizeof(Node);
}

}  // namespace rote
