#include "rote/point_ops.hpp"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include "rote/boxes.hpp"
#include "rote/kdtree.hpp"

namespace rote {

namespace {

void require(bool ok, const std::string& message) {
  if (!ok) throw InvalidArgument(message);
}

// Sizes shared by every op: counts must be positive and the coordinates
// addressable with 64-bit offsets.
void check_cloud_sizes(std::int64_t batch, std::int64_t n, const char* what) {
  require(batch >= 1, std::string(what) + ": the batch is empty");
  require(n >= 1, std::string(what) + " is empty");
  require(n < std::numeric_limits<std::int32_t>::max() / 2,
          std::string(what) + " has too many points (" + std::to_string(n) + ")");
}

PointView cloud(const float* data, std::int64_t b, std::int64_t n) { return PointView{data + b * n * 3, n, 3}; }

// Throws naming the first [cloud, point] whose coordinates are NaN or inf.
void require_finite(const float* xyz, std::int64_t batch, std::int64_t n, const char* what, int threads) {
  const std::int64_t count = batch * n;
  std::int64_t first_bad = count;
#pragma omp parallel for reduction(min : first_bad) schedule(static) num_threads(threads_for(3.0 * count, threads))
  for (std::int64_t i = 0; i < count; ++i) {
    const float* p = xyz + 3 * i;
    if (!(std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2]))) first_bad = std::min(first_bad, i);
  }
  require(first_bad == count, std::string(what) + " has non-finite coordinates (NaN or inf), first at [" +
                                  std::to_string(first_bad / n) + ", " + std::to_string(first_bad % n) + "]");
}

// ------------------------------------------------------------ furthest points

// One cloud in structure-of-arrays form with its running minimum squared
// distance to the chosen set.
struct FpsCloud {
  std::vector<float> x, y, z;
  std::vector<double> mind;

  FpsCloud(const float* xyz, std::int64_t n) : x(n), y(n), z(n), mind(n, std::numeric_limits<double>::infinity()) {
    for (std::int64_t j = 0; j < n; ++j) {
      x[j] = xyz[3 * j];
      y[j] = xyz[3 * j + 1];
      z[j] = xyz[3 * j + 2];
    }
  }
};

struct Farthest {
  double d;
  std::int64_t i;
};

// Lowers mind[begin, end) by the squared distances to point `chosen` and
// returns the farthest point of the range (ties: lowest index). Blocks of
// kFpsBlock points are updated with a vectorised max reduction (exact: the
// values are finite, and the maximum does not depend on the order); the
// index is then found in the first block that reaches the maximum.
constexpr std::int64_t kFpsBlock = 256;

Farthest update_range(FpsCloud& c, std::int64_t chosen, std::int64_t begin, std::int64_t end) {
  const double cx = c.x[chosen], cy = c.y[chosen], cz = c.z[chosen];
  const float* x = c.x.data();
  const float* y = c.y.data();
  const float* z = c.z.data();
  double* mind = c.mind.data();
  double best = -1.0;
  std::int64_t best_block = begin;
  for (std::int64_t b0 = begin; b0 < end; b0 += kFpsBlock) {
    const std::int64_t b1 = std::min(end, b0 + kFpsBlock);
    double block_max = -1.0;
#pragma omp simd reduction(max : block_max)
    for (std::int64_t j = b0; j < b1; ++j) {
      const double dx = static_cast<double>(x[j]) - cx;
      const double dy = static_cast<double>(y[j]) - cy;
      const double dz = static_cast<double>(z[j]) - cz;
      const double d = dx * dx + dy * dy + dz * dz;
      const double m = d < mind[j] ? d : mind[j];
      mind[j] = m;
      block_max = m > block_max ? m : block_max;
    }
    if (block_max > best) {
      best = block_max;
      best_block = b0;
    }
  }
  if (begin == end) return Farthest{-1.0, begin};
  std::int64_t i = best_block;
  while (mind[i] != best) ++i;
  return Farthest{best, i};
}

void fps_serial(const float* xyz, std::int64_t n, std::int64_t npoint, std::int64_t* out) {
  FpsCloud c(xyz, n);
  std::int64_t chosen = 0;
  out[0] = 0;
  for (std::int64_t s = 1; s < npoint; ++s) {
    chosen = update_range(c, chosen, 0, n).i;
    out[s] = chosen;
  }
}

// One cloud, the points of every step split over `threads` threads. Each
// thread writes its range's farthest point into a slot; the slots are
// double-buffered by step parity, so one barrier per step suffices.
void fps_parallel(const float* xyz, std::int64_t n, std::int64_t npoint, std::int64_t* out, int threads) {
  FpsCloud c(xyz, n);
  std::vector<Farthest> slots(2 * static_cast<std::size_t>(threads));
  out[0] = 0;
#pragma omp parallel num_threads(threads)
  {
    const int t = omp_get_thread_num();
    const int nt = omp_get_num_threads();
    const std::int64_t begin = n * t / nt, end = n * (t + 1) / nt;
    std::int64_t chosen = 0;
    for (std::int64_t s = 1; s < npoint; ++s) {
      Farthest* slot = slots.data() + (s & 1) * threads;
      slot[t] = update_range(c, chosen, begin, end);
#pragma omp barrier
      // Every thread reduces the slots itself (in range order, so ties go to
      // the lowest index) rather than waiting for one thread to do it.
      Farthest best = slot[0];
      for (int u = 1; u < nt; ++u) {
        if (slot[u].d > best.d) best = slot[u];
      }
      chosen = best.i;
      if (t == 0) out[s] = chosen;
    }
  }
}

// Below this many points per thread, splitting one cloud's steps over
// threads costs more in barriers than it saves.
constexpr std::int64_t kFpsPointsPerThread = 4096;

// ---------------------------------------------------------------- ball query

// Queries per neighbour-list chunk: bounds the memory of the full lists.
constexpr std::int64_t kBallQueryChunk = 2048;

// ------------------------------------------------------------------ RoI pool

// SplitMix64 (Steele, Lea, Flood 2014): a small, well-mixed generator whose
// sequence depends only on its seed.
class SplitMix64 {
 public:
  explicit SplitMix64(std::uint64_t seed) : state_(seed) {}
  std::uint64_t next() {
    std::uint64_t z = (state_ += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  // Uniform in [0, 1) with 53 random bits.
  double uniform() { return static_cast<double>(next() >> 11) * (1.0 / 9007199254740992.0); }

 private:
  std::uint64_t state_;
};

// Writes num_sampled of the count indices src[0..count) into dst.
void sample_box(const std::int64_t* src, std::int64_t count, std::int64_t num_sampled, bool random, std::uint64_t seed,
                std::int64_t* dst) {
  if (count < num_sampled) {
    for (std::int64_t j = 0; j < num_sampled; ++j) dst[j] = src[j % count];
  } else if (!random || count == num_sampled) {
    std::copy(src, src + num_sampled, dst);
  } else {
    // Selection sampling (Knuth, TAOCP vol. 2, Algorithm S): take each
    // candidate with probability (still needed) / (still left); the subset
    // is uniform and comes out in index order.
    SplitMix64 rng(seed);
    std::int64_t taken = 0;
    for (std::int64_t j = 0; j < count && taken < num_sampled; ++j) {
      if (rng.uniform() * static_cast<double>(count - j) < static_cast<double>(num_sampled - taken)) {
        dst[taken++] = src[j];
      }
    }
  }
}

}  // namespace

void furthest_point_sample(const float* xyz, std::int64_t batch, std::int64_t n, std::int64_t npoint, std::int64_t* out,
                           int num_threads) {
  check_cloud_sizes(batch, n, "xyz");
  require(npoint >= 1 && npoint <= n,
          "npoint must be in [1, N] = [1, " + std::to_string(n) + "], got " + std::to_string(npoint));
  const int threads = resolve_threads(num_threads);
  require_finite(xyz, batch, n, "xyz", threads);
  const int per_cloud = static_cast<int>(std::min<std::int64_t>(threads, n / kFpsPointsPerThread));
  if (batch < threads && per_cloud >= 2) {
    for (std::int64_t b = 0; b < batch; ++b) fps_parallel(xyz + b * n * 3, n, npoint, out + b * npoint, per_cloud);
    return;
  }
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads_for(double(batch) * n * npoint, threads))
  for (std::int64_t b = 0; b < batch; ++b) fps_serial(xyz + b * n * 3, n, npoint, out + b * npoint);
}

void ball_query(const float* xyz, std::int64_t batch, std::int64_t n, const float* new_xyz, std::int64_t m,
                double radius, std::int64_t nsample, std::int64_t* idx, std::uint8_t* found, int num_threads) {
  check_cloud_sizes(batch, n, "xyz");
  check_cloud_sizes(batch, m, "new_xyz");
  require(radius > 0.0 && std::isfinite(radius),
          "radius must be a positive finite number, got " + std::to_string(radius));
  require(nsample >= 1, "nsample must be at least 1, got " + std::to_string(nsample));
  const int all = resolve_threads(num_threads);
  require_finite(xyz, batch, n, "xyz", all);
  require_finite(new_xyz, batch, m, "new_xyz", all);
  // Work per cloud: indexing the points, then every query's cells.
  const int threads = threads_for(double(n) + double(m) * (16.0 + double(nsample)), all);
  for (std::int64_t b = 0; b < batch; ++b) {
    // The KD-tree rather than the radius grid: at PointNet++'s sizes (10^2 to
    // 10^4 points, radii from 0.1 m to the whole cloud) it builds and
    // searches faster, and it has no limit on span / radius.
    const KDTree tree(cloud(xyz, b, n), 16, threads);
    for (std::int64_t q0 = 0; q0 < m; q0 += kBallQueryChunk) {
      const std::int64_t q1 = std::min(m, q0 + kBallQueryChunk);
      const PointView queries{new_xyz + (b * m + q0) * 3, q1 - q0, 3};
      const NeighborLists lists = tree.search_radius(queries, &radius, false, threads);
#pragma omp parallel for schedule(static) num_threads(threads_for(double(q1 - q0) * nsample, threads))
      for (std::int64_t q = q0; q < q1; ++q) {
        const std::int64_t* first = lists.indices.data() + lists.offsets[q - q0];
        const std::int64_t count = std::min(nsample, lists.offsets[q - q0 + 1] - lists.offsets[q - q0]);
        std::int64_t* row = idx + (b * m + q) * nsample;
        std::copy(first, first + count, row);
        std::fill(row + count, row + nsample, count > 0 ? first[0] : 0);
        found[b * m + q] = count > 0;
      }
    }
  }
}

void three_nn(const float* unknown, std::int64_t batch, std::int64_t n, const float* known, std::int64_t m, float* dist,
              std::int64_t* idx, int num_threads) {
  check_cloud_sizes(batch, n, "unknown");
  check_cloud_sizes(batch, m, "known");
  const int all = resolve_threads(num_threads);
  require_finite(unknown, batch, n, "unknown", all);
  require_finite(known, batch, m, "known", all);
  // Work per cloud: building the tree, then a descent of ~log m per query.
  const int threads = threads_for(double(m) + double(n) * (8.0 + std::log2(double(m))), all);
  std::vector<double> d(static_cast<std::size_t>(n) * 3);
  for (std::int64_t b = 0; b < batch; ++b) {
    const KDTree tree(cloud(known, b, m), 16, threads);
    std::int64_t* ib = idx + b * n * 3;
    float* db = dist + b * n * 3;
    tree.knn(cloud(unknown, b, n), 3, ib, d.data(), threads);
    for (std::int64_t i = 0; i < n; ++i) {
      for (int j = 0; j < 3; ++j) {
        // knn pads with -1 when m < 3: repeat the last valid neighbour.
        if (ib[3 * i + j] < 0) {
          ib[3 * i + j] = ib[3 * i + j - 1];
          d[3 * i + j] = d[3 * i + j - 1];
        }
        db[3 * i + j] = static_cast<float>(d[3 * i + j]);
      }
    }
  }
}

void roi_pool_indices(const float* points, std::int64_t batch, std::int64_t n, const double* boxes, std::int64_t k,
                      std::int64_t num_sampled, double enlarge, bool random, std::uint64_t seed, std::int64_t* idx,
                      std::uint8_t* empty, int num_threads) {
  check_cloud_sizes(batch, n, "points");
  require(k >= 0, "the number of boxes must not be negative");
  require(num_sampled >= 1, "num_sampled must be at least 1, got " + std::to_string(num_sampled));
  require(enlarge >= 0.0 && std::isfinite(enlarge), "enlarge must be finite and >= 0, got " + std::to_string(enlarge));
  check_boxes(boxes, batch * k, 7, 3, 3, "boxes");
  const int all = resolve_threads(num_threads);
  require_finite(points, batch, n, "points", all);
  const int threads = threads_for(double(n) + double(k) * num_sampled, all);
  std::vector<double> grown(static_cast<std::size_t>(k) * 7);
  for (std::int64_t b = 0; b < batch; ++b) {
    const double* src = boxes + b * k * 7;
    for (std::int64_t i = 0; i < k * 7; ++i) grown[i] = src[i];
    for (std::int64_t r = 0; r < k; ++r) {
      for (int a = 3; a < 6; ++a) grown[7 * r + a] += 2.0 * enlarge;
    }
    const NeighborLists lists = box_point_indices(cloud(points, b, n), grown.data(), k, threads);
#pragma omp parallel for schedule(dynamic, 16) num_threads(threads_for(double(k) * num_sampled, threads))
    for (std::int64_t r = 0; r < k; ++r) {
      const std::int64_t count = lists.offsets[r + 1] - lists.offsets[r];
      std::int64_t* row = idx + (b * k + r) * num_sampled;
      empty[b * k + r] = count == 0;
      if (count == 0) {
        std::fill(row, row + num_sampled, 0);
        continue;
      }
      // One independent stream per (seed, cloud, box).
      SplitMix64 mix(seed ^ (0x632BE59BD9B4E019ull * static_cast<std::uint64_t>(b + 1)));
      const std::uint64_t box_seed = mix.next() + 0xD1B54A32D192ED03ull * static_cast<std::uint64_t>(r);
      sample_box(lists.indices.data() + lists.offsets[r], count, num_sampled, random, box_seed, row);
    }
  }
}

}  // namespace rote
