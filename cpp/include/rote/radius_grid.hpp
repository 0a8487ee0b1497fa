// Fixed-radius neighbour search on a uniform voxel-hash grid.
//
// The grid's cell edge is (a hair more than) the search radius, so every
// neighbour of a query lies in the 3 x 3 x 3 block of cells around it. Points
// are stored contiguously cell by cell (12 bytes each, plus 4 for their
// original index when index results are wanted), and a hash table maps a cell
// to its range. Queries are processed cell by cell (sorted by cell) so that
// the 27 cell look-ups are shared by all queries of a cell and the points they
// touch stay in cache; results come back in the caller's order.
//
// Distances are computed in double precision from float32 coordinates and
// compared strictly: a point counts if |p - q|^2 < r^2.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

#include "rote/common.hpp"

namespace rote {

// The lattice shared by grids that must agree on cell keys: origin and cell
// edge. Coordinates map to integer cells; a cell is packed into 63 bits.
class GridFrame {
 public:
  static constexpr int kBits = 21;
  static constexpr std::int64_t kCellsPerAxis = std::int64_t(1) << kBits;

  GridFrame() = default;
  // A frame of cells of edge just above `radius` covering the axis-aligned
  // box [lo, hi]. Throws InvalidArgument if the box spans too many cells.
  GridFrame(double radius, const std::array<double, 3>& lo, const std::array<double, 3>& hi);

  double radius() const { return radius_; }
  double cell() const { return cell_; }
  const std::array<double, 3>& origin() const { return origin_; }

  // Integer cell of a point (may fall outside the frame for queries).
  std::array<std::int64_t, 3> cell_of(const float* p) const {
    return {static_cast<std::int64_t>(std::floor((p[0] - origin_[0]) * inv_cell_)),
            static_cast<std::int64_t>(std::floor((p[1] - origin_[1]) * inv_cell_)),
            static_cast<std::int64_t>(std::floor((p[2] - origin_[2]) * inv_cell_))};
  }
  static bool inside(const std::array<std::int64_t, 3>& c) {
    return c[0] >= 0 && c[1] >= 0 && c[2] >= 0 && c[0] < kCellsPerAxis && c[1] < kCellsPerAxis &&
           c[2] < kCellsPerAxis;
  }
  static std::uint64_t pack(const std::array<std::int64_t, 3>& c) {
    return (std::uint64_t(c[0]) << (2 * kBits)) | (std::uint64_t(c[1]) << kBits) | std::uint64_t(c[2]);
  }
  // Squared distance from p to the box of cell c, shrunk by a relative margin
  // so that rounding can only keep a cell, never wrongly skip one.
  double min_dist2(const float* p, const std::array<std::int64_t, 3>& c) const;

  // Bounding box of a cloud (NaN-free input assumed).
  static void bounds(const PointView& points, std::array<double, 3>& lo, std::array<double, 3>& hi);

 private:
  double radius_ = 0.0;
  double cell_ = 0.0;
  double inv_cell_ = 0.0;
  std::array<double, 3> origin_{0.0, 0.0, 0.0};
};

// Open-addressing hash table from packed cell keys to dense cell ids.
class CellTable {
 public:
  static constexpr std::uint64_t kEmpty = ~std::uint64_t(0);

  void reserve(std::size_t expected_cells);
  // Id of `key`, inserting it with the next free id if it is new.
  std::int32_t insert(std::uint64_t key);
  // Id of `key`, or -1.
  std::int32_t find(std::uint64_t key) const {
    std::size_t slot = hash(key) & mask_;
    while (true) {
      const std::uint64_t k = keys_[slot];
      if (k == key) return ids_[slot];
      if (k == kEmpty) return -1;
      slot = (slot + 1) & mask_;
    }
  }
  std::size_t size() const { return size_; }
  std::size_t memory_bytes() const { return keys_.capacity() * 8 + ids_.capacity() * 4; }

 private:
  static std::size_t hash(std::uint64_t k) {
    k ^= k >> 31;
    k *= 0x9E3779B97F4A7C15ull;
    k ^= k >> 29;
    return static_cast<std::size_t>(k);
  }
  void grow();

  std::vector<std::uint64_t> keys_;
  std::vector<std::int32_t> ids_;
  std::size_t mask_ = 0;
  std::size_t size_ = 0;
};

// A contiguous run of stored points (one cell) and the cell it came from.
struct CellRange {
  std::int32_t begin;
  std::int32_t end;
  std::array<std::int64_t, 3> cell;
};

class RadiusGrid {
 public:
  // Index `points` for strict fixed-radius queries. `keep_indices` stores the
  // original index of each point (needed by search(), not by count()).
  RadiusGrid(const PointView& points, double radius, bool keep_indices = true, int num_threads = 0);
  // Same, on a lattice shared with other grids (see TraversalIndex).
  RadiusGrid(const PointView& points, const GridFrame& frame, bool keep_indices, int num_threads);

  const GridFrame& frame() const { return frame_; }
  std::int64_t size() const { return static_cast<std::int64_t>(xyz_.size() / 3); }
  double radius() const { return frame_.radius(); }

  // Number of indexed points strictly within the radius of each query.
  void count(const PointView& queries, std::int32_t* out, int num_threads = 0) const;
  // Indices (ascending) of the points strictly within the radius of each query.
  NeighborLists search(const PointView& queries, int num_threads = 0) const;

  // Appends to `out` the non-empty cells among the 27 around `cell`.
  void neighbor_cells(const std::array<std::int64_t, 3>& cell, std::vector<CellRange>& out) const;
  // Points of cell ranges within the radius of q.
  std::int32_t count_in(const float* q, const std::vector<CellRange>& cells) const;

  std::size_t memory_bytes() const;

 private:
  void build(const PointView& points, bool keep_indices);

  GridFrame frame_;
  std::vector<float> xyz_;              // stored points, cell by cell
  std::vector<std::int32_t> original_;  // original index of each stored point (optional)
  std::vector<std::int32_t> cell_start_;  // cell id -> first stored point; size cells + 1
  CellTable table_;
};

// Groups query rows by grid cell: order[] lists query indices so that equal
// cells are adjacent; runs[k] .. runs[k + 1] is one cell's block of order[].
struct QueryBlocks {
  std::vector<std::int64_t> order;
  std::vector<std::int64_t> runs;
  std::vector<std::array<std::int64_t, 3>> cells;  // the cell of each run
};
QueryBlocks group_queries(const PointView& queries, const GridFrame& frame, int num_threads);

}  // namespace rote
