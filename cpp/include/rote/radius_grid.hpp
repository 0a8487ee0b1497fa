// Fixed-radius neighbour search on a uniform voxel-hash grid.
//
// Cells have an edge s of (a hair more than) twice the radius r. A query in
// one half of a cell along an axis can only have neighbours in that cell and
// the adjacent one on the same side, so every query looks at 2 x 2 x 2 cells.
// Queries are grouped by half-cell (all queries of a group share the same 8
// cells, looked up once) and the groups are processed in spatial order, so
// the points they touch stay in cache. Results come back in the caller's order.
//
// One index can hold several point sets (the T traversals of a PP-score):
// within a cell, points are stored set by set, so a single cell look-up serves
// every set. Building is a parallel two-level counting sort: points are first
// scattered to tiles of 16^3 cells, then sorted by cell inside each tile (a
// cache-sized problem), so no step hashes millions of points at random.
//
// Distances are computed in double precision from the float32 coordinates and
// compared strictly: a point counts if |p - q|^2 < r^2.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <memory>
#include <utility>
#include <vector>

#include "rote/band_count.hpp"
#include "rote/common.hpp"

namespace rote {

using Cell = std::array<std::int64_t, 3>;

// Large blocks (index arrays of tens of megabytes) on 2 MiB boundaries,
// with transparent huge pages requested where the kernel offers them: the
// first write to a fresh array then takes one page fault per 2 MiB instead
// of one per 4 KiB, which was a visible part of building a large index.
void* allocate_large(std::size_t bytes);
void free_large(void* p) noexcept;
constexpr std::size_t kLargeBlock = std::size_t(4) << 20;

// std::allocator whose resize() leaves new elements uninitialised: index
// arrays of hundreds of megabytes are written right after, so zeroing them
// first would only cost time.
template <typename T>
struct UninitializedAllocator : std::allocator<T> {
  using value_type = T;
  template <typename U>
  struct rebind {
    using other = UninitializedAllocator<U>;
  };
  UninitializedAllocator() = default;
  template <typename U>
  UninitializedAllocator(const UninitializedAllocator<U>&) noexcept {}
  T* allocate(std::size_t n) {
    if (n * sizeof(T) < kLargeBlock) return std::allocator<T>::allocate(n);
    return static_cast<T*>(allocate_large(n * sizeof(T)));
  }
  void deallocate(T* p, std::size_t n) noexcept {
    if (n * sizeof(T) < kLargeBlock) {
      std::allocator<T>::deallocate(p, n);
    } else {
      free_large(p);
    }
  }
  template <typename U>
  void construct(U* p) noexcept {
    ::new (static_cast<void*>(p)) U;
  }
  template <typename U, typename... Args>
  void construct(U* p, Args&&... args) {
    ::new (static_cast<void*>(p)) U(std::forward<Args>(args)...);
  }
};
template <typename T>
using UninitializedVector = std::vector<T, UninitializedAllocator<T>>;

// The integer lattice of an index: origin, cell edge and packing of cells
// into 63-bit keys (21 bits per axis).
class GridFrame {
 public:
  static constexpr int kBits = 21;
  static constexpr std::int64_t kCellsPerAxis = std::int64_t(1) << kBits;

  GridFrame() = default;
  // Cells of edge `edge` covering [lo, hi] with one cell of margin on each
  // side. Throws InvalidArgument if that spans more than 2^21 cells per axis.
  GridFrame(double edge, const std::array<double, 3>& lo, const std::array<double, 3>& hi);

  double edge() const { return edge_; }

  Cell cell_of(const float* p) const {
    return {floor_to_int((p[0] - origin_[0]) * inv_edge_), floor_to_int((p[1] - origin_[1]) * inv_edge_),
            floor_to_int((p[2] - origin_[2]) * inv_edge_)};
  }
  // floor() as an integer without a libm call (baseline x86-64 has no SSE4.1
  // rounding instruction); values are far below 2^62 after the span check.
  static std::int64_t floor_to_int(double x) {
    if (!(x > -4.0e18 && x < 4.0e18)) return x > 0 ? std::int64_t(4e18) : -std::int64_t(4e18);
    const std::int64_t i = static_cast<std::int64_t>(x);
    return i - (static_cast<double>(i) > x);
  }
  // The lattice with half the edge and the same origin (the query groups).
  GridFrame halved() const;
  const std::array<double, 3>& origin() const { return origin_; }

  static bool inside(const Cell& c) {
    return c[0] >= 0 && c[1] >= 0 && c[2] >= 0 && c[0] < kCellsPerAxis && c[1] < kCellsPerAxis && c[2] < kCellsPerAxis;
  }
  static std::uint64_t pack(const Cell& c) {
    return (std::uint64_t(c[0]) << (2 * kBits)) | (std::uint64_t(c[1]) << kBits) | std::uint64_t(c[2]);
  }
  static Cell unpack(std::uint64_t key) {
    const std::uint64_t m = (std::uint64_t(1) << kBits) - 1;
    return {std::int64_t(key >> (2 * kBits)), std::int64_t((key >> kBits) & m), std::int64_t(key & m)};
  }
  // Squared distance from p to the box of cell c, shrunk by a tiny relative
  // margin so that rounding can only keep a cell, never wrongly skip one.
  double min_dist2(const float* p, const Cell& c) const {
    double d2 = 0.0;
    for (int a = 0; a < 3; ++a) {
      const double lo = origin_[a] + static_cast<double>(c[a]) * edge_;
      const double hi = lo + edge_;
      const double x = p[a];
      const double d = x < lo ? lo - x : (x > hi ? x - hi : 0.0);
      d2 += d * d;
    }
    return d2 * (1.0 - 1e-9) - 1e-12 * edge_ * edge_;
  }

  // Bounding box of the union of clouds; lo = hi = 0 if all are empty.
  static void bounds(const std::vector<PointView>& clouds, std::array<double, 3>& lo, std::array<double, 3>& hi,
                     int num_threads = 0);

 private:
  void check_span() const;

  double edge_ = 0.0;
  double inv_edge_ = 0.0;
  std::array<double, 3> origin_{0.0, 0.0, 0.0};
  std::array<double, 3> hi_{0.0, 0.0, 0.0};
};

// Open-addressing hash table from packed cell keys to dense ids (one 16-byte
// slot per entry, so a look-up touches one cache line).
class CellTable {
 public:
  static constexpr std::uint64_t kEmpty = ~std::uint64_t(0);

  void reserve(std::size_t expected);
  // Id of `key`, inserting it with the next free id if it is new. Not thread-safe.
  std::int32_t insert(std::uint64_t key);
  // Inserts (key, id); keys must be unique. Safe to call from many threads
  // once reserve() has made room for every key.
  void insert_unique_concurrent(std::uint64_t key, std::int32_t id);
  std::int32_t find(std::uint64_t key) const {
    if (slots_.empty()) return -1;
    std::size_t s = hash(key) & mask_;
    while (true) {
      const Slot& slot = slots_[s];
      if (slot.key == key) return slot.id;
      if (slot.key == kEmpty) return -1;
      s = (s + 1) & mask_;
    }
  }
  std::size_t size() const { return size_; }
  void set_size(std::size_t n) { size_ = n; }
  std::size_t memory_bytes() const { return slots_.capacity() * sizeof(Slot); }

  static std::size_t hash(std::uint64_t k) {
    k ^= k >> 31;
    k *= 0x9E3779B97F4A7C15ull;
    k ^= k >> 29;
    return static_cast<std::size_t>(k);
  }

 private:
  struct Slot {
    std::uint64_t key;
    std::int32_t id;
    std::int32_t unused;
  };
  void grow();

  std::vector<Slot> slots_;
  std::size_t mask_ = 0;
  std::size_t size_ = 0;
};

// Queries grouped by the cell they fall in: order[runs[g] .. runs[g + 1]) are
// the query rows of group g, whose cell is cells[g]. Groups are sorted by
// cell key (spatial order); queries outside the lattice are left out.
struct QueryGroups {
  std::vector<std::int64_t> order;
  std::vector<std::int64_t> runs;
  std::vector<Cell> cells;
};
QueryGroups group_queries(const PointView& queries, const GridFrame& frame);

// A cell found around a query group: its lattice cell and its id.
struct FoundCell {
  Cell cell;
  std::int32_t id;
};

// Points of one or more sets, indexed by cells of edge 2r.
class CellIndex {
 public:
  CellIndex(const std::vector<PointView>& sets, double radius, bool keep_indices, int num_threads);

  int num_sets() const { return num_sets_; }
  double radius() const { return radius_; }
  std::int64_t num_points() const { return static_cast<std::int64_t>(x_.size()); }
  std::size_t memory_bytes() const;

  // Calls visit(row, q, cells) for every query inside the lattice, with the
  // (at most 8) non-empty cells that can hold its neighbours. Parallel over
  // query groups; `visit` must be safe to call concurrently for distinct rows.
  template <typename Visit>
  void for_each_query(const PointView& queries, int num_threads, Visit&& visit) const;

  // Points of set `s` in cell `id` strictly within the radius of q.
  std::int32_t count_in(const float* q, std::int32_t id, int s) const {
    return count_range(q, set_start_[static_cast<std::size_t>(id) * num_sets_ + s],
                       set_start_[static_cast<std::size_t>(id) * num_sets_ + s + 1]);
  }
  // Appends the original row indices (within their set) of set s's points
  // in cell `id` strictly within the radius of q. Needs keep_indices.
  void collect_in(const float* q, std::int32_t id, int s, std::vector<std::int64_t>& out) const;
  // Whether cell c can hold a point within the radius of q.
  bool may_reach(const float* q, const Cell& c) const { return frame_.min_dist2(q, c) < r2_; }

 private:
  std::int32_t count_range(const float* q, std::int32_t begin, std::int32_t end) const {
    // A float32 pass (band_count.hpp: 4 lanes, 8 with AVX2; coordinates stored per axis)
    // decides every point except those within a relative 1e-5 of the
    // radius, whose float rounding could go either way; if any point falls
    // in that band, the range is recounted exactly in double precision.
    const BandCounts c = band_count_(x_.data() + begin, y_.data() + begin, z_.data() + begin, end - begin, q[0], q[1],
                                     q[2], r2_inner_, r2_outer_);
    return c.sure == c.maybe ? c.sure : count_range_exact(q, begin, end);
  }
  std::int32_t count_range_exact(const float* q, std::int32_t begin, std::int32_t end) const {
    const double qx = q[0], qy = q[1], qz = q[2];
    std::int32_t n = 0;
    for (std::int32_t j = begin; j < end; ++j) {
      const double dx = static_cast<double>(x_[j]) - qx;
      const double dy = static_cast<double>(y_[j]) - qy;
      const double dz = static_cast<double>(z_[j]) - qz;
      n += (dx * dx + dy * dy + dz * dz) < r2_;
    }
    return n;
  }
  void build(const std::vector<PointView>& sets, const std::array<double, 3>& lo, const std::array<double, 3>& hi,
             bool keep_indices, int num_threads);

  double radius_ = 0.0;
  double r2_ = 0.0;
  float r2_inner_ = 0.0f;                         // r^2 (1 - 1e-5) and r^2 (1 + 1e-5): the float32
  float r2_outer_ = 0.0f;                         // pass is only trusted outside this band
  BandCountFn band_count_ = band_count_kernel();  // the CPU's build of the float32 pass
  int num_sets_ = 0;
  GridFrame frame_;                             // cells of edge 2r (1 + margin)
  GridFrame groups_;                            // half cells: the query groups
  UninitializedVector<float> x_, y_, z_;        // points, cell by cell, set by set within a cell
  UninitializedVector<std::int32_t> original_;  // row of each stored point in its set (optional)
  std::vector<std::int32_t> set_start_;         // (cell, set) -> first stored point; size cells*S + 1
  CellTable table_;                             // cell key -> cell id
};

// Fixed-radius neighbour index over one cloud.
class RadiusGrid {
 public:
  RadiusGrid(const PointView& points, double radius, bool keep_indices = true, int num_threads = 0);

  double radius() const { return index_.radius(); }
  std::int64_t size() const { return index_.num_points(); }
  std::size_t memory_bytes() const { return index_.memory_bytes(); }

  // Number of indexed points strictly within the radius of each query.
  void count(const PointView& queries, std::int32_t* out, int num_threads = 0) const;
  // Indices (ascending) of the points strictly within the radius of each query.
  NeighborLists search(const PointView& queries, int num_threads = 0) const;

 private:
  CellIndex index_;
  bool keep_indices_;
};

// ------------------------------------------------------------ implementation

template <typename Visit>
void CellIndex::for_each_query(const PointView& queries, int num_threads, Visit&& visit) const {
  const QueryGroups groups = group_queries(queries, groups_);
  const std::int64_t ngroups = static_cast<std::int64_t>(groups.cells.size());
#pragma omp parallel num_threads(threads_for(100.0 * queries.n, num_threads))
  {
    // Consecutive groups are neighbours and share cells: a small
    // direct-mapped cache of recent look-ups avoids most hash-table misses.
    constexpr std::size_t kCache = 1024;
    std::array<std::uint64_t, kCache> cache_key;
    std::array<std::int32_t, kCache> cache_id;
    cache_key.fill(CellTable::kEmpty);
    std::vector<FoundCell> found;
    found.reserve(8);
#pragma omp for schedule(dynamic, 64)
    for (std::int64_t g = 0; g < ngroups; ++g) {
      const Cell& h = groups.cells[g];
      // Half-cell h lies in cell h / 2; its lower half looks at the cell
      // below, its upper half at the cell above.
      Cell base;
      for (int a = 0; a < 3; ++a) base[a] = (h[a] >> 1) - 1 + (h[a] & 1);
      found.clear();
      for (int corner = 0; corner < 8; ++corner) {
        const Cell c{base[0] + (corner >> 2), base[1] + ((corner >> 1) & 1), base[2] + (corner & 1)};
        if (!GridFrame::inside(c)) continue;
        const std::uint64_t key = GridFrame::pack(c);
        const std::size_t slot = CellTable::hash(key) & (kCache - 1);
        std::int32_t id;
        if (cache_key[slot] == key) {
          id = cache_id[slot];
        } else {
          id = table_.find(key);
          cache_key[slot] = key;
          cache_id[slot] = id;
        }
        if (id >= 0) found.push_back(FoundCell{c, id});
      }
      if (found.empty()) continue;
      for (std::int64_t k = groups.runs[g]; k < groups.runs[g + 1]; ++k) {
        const std::int64_t row = groups.order[k];
        visit(row, queries[row], found);
      }
    }
  }
}

}  // namespace rote
