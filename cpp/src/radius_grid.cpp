#include "rote/radius_grid.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <omp.h>

namespace rote {

namespace {
// The cell edge exceeds the radius by this relative margin, so that rounding
// in the cell computation can never put two points closer than the radius
// more than one cell apart.
constexpr double kCellMargin = 1e-6;
}  // namespace

GridFrame::GridFrame(double radius, const std::array<double, 3>& lo, const std::array<double, 3>& hi)
    : radius_(radius) {
  if (!(radius > 0.0) || !std::isfinite(radius)) {
    throw InvalidArgument("radius must be a positive finite number, got " + std::to_string(radius));
  }
  cell_ = radius * (1.0 + kCellMargin);
  inv_cell_ = 1.0 / cell_;
  for (int a = 0; a < 3; ++a) {
    // One empty cell of margin below the lowest point: every query within the
    // radius of a point then maps to a cell inside the frame.
    origin_[a] = lo[a] - cell_;
    const double span = (hi[a] - origin_[a]) * inv_cell_ + 2.0;
    if (!(span < static_cast<double>(kCellsPerAxis))) {
      throw InvalidArgument("the cloud spans " + std::to_string(hi[a] - lo[a]) +
                            " m along one axis, more than 2^21 cells of the radius " +
                            std::to_string(radius) + " m; use a larger radius, crop the cloud or use KDTree");
    }
  }
}

double GridFrame::min_dist2(const float* p, const std::array<std::int64_t, 3>& c) const {
  double d2 = 0.0;
  for (int a = 0; a < 3; ++a) {
    const double lo = origin_[a] + static_cast<double>(c[a]) * cell_;
    const double hi = lo + cell_;
    const double x = p[a];
    const double d = x < lo ? lo - x : (x > hi ? x - hi : 0.0);
    d2 += d * d;
  }
  // Shrink: a cell is skipped only if it is clearly beyond the radius.
  return d2 * (1.0 - 1e-9) - 1e-12 * cell_ * cell_;
}

void GridFrame::bounds(const PointView& points, std::array<double, 3>& lo, std::array<double, 3>& hi) {
  float l[3] = {std::numeric_limits<float>::infinity(), std::numeric_limits<float>::infinity(),
                std::numeric_limits<float>::infinity()};
  float h[3] = {-l[0], -l[1], -l[2]};
#pragma omp parallel for reduction(min : l[:3]) reduction(max : h[:3]) schedule(static)
  for (std::int64_t i = 0; i < points.n; ++i) {
    const float* p = points[i];
    for (int a = 0; a < 3; ++a) {
      l[a] = std::min(l[a], p[a]);
      h[a] = std::max(h[a], p[a]);
    }
  }
  for (int a = 0; a < 3; ++a) {
    lo[a] = points.n ? l[a] : 0.0;
    hi[a] = points.n ? h[a] : 0.0;
  }
}

// ---------------------------------------------------------------- CellTable

void CellTable::reserve(std::size_t expected_cells) {
  std::size_t cap = 16;
  while (cap < 2 * expected_cells) cap <<= 1;
  keys_.assign(cap, kEmpty);
  ids_.assign(cap, -1);
  mask_ = cap - 1;
  size_ = 0;
}

void CellTable::grow() {
  std::vector<std::uint64_t> old_keys;
  std::vector<std::int32_t> old_ids;
  old_keys.swap(keys_);
  old_ids.swap(ids_);
  const std::size_t cap = old_keys.size() * 2;
  keys_.assign(cap, kEmpty);
  ids_.assign(cap, -1);
  mask_ = cap - 1;
  for (std::size_t s = 0; s < old_keys.size(); ++s) {
    if (old_keys[s] == kEmpty) continue;
    std::size_t slot = hash(old_keys[s]) & mask_;
    while (keys_[slot] != kEmpty) slot = (slot + 1) & mask_;
    keys_[slot] = old_keys[s];
    ids_[slot] = old_ids[s];
  }
}

std::int32_t CellTable::insert(std::uint64_t key) {
  if (keys_.empty()) reserve(16);
  std::size_t slot = hash(key) & mask_;
  while (true) {
    const std::uint64_t k = keys_[slot];
    if (k == key) return ids_[slot];
    if (k == kEmpty) break;
    slot = (slot + 1) & mask_;
  }
  if (2 * (size_ + 1) > keys_.size()) {
    grow();
    return insert(key);
  }
  keys_[slot] = key;
  ids_[slot] = static_cast<std::int32_t>(size_);
  return static_cast<std::int32_t>(size_++);
}

// ---------------------------------------------------------------- grouping

namespace {

// Cell ids of all points (first-seen order) and the table that maps cells to
// them; -1 for points outside the frame. Sequential hashing is fast because
// consecutive LiDAR points usually share a cell (last-key shortcut).
std::vector<std::int32_t> assign_cells(const PointView& points, const GridFrame& frame, CellTable& table,
                                       std::vector<std::array<std::int64_t, 3>>* cells_out,
                                       std::size_t expected_cells) {
  table.reserve(expected_cells);
  std::vector<std::int32_t> cell_of(static_cast<std::size_t>(points.n));
  std::uint64_t last_key = CellTable::kEmpty;
  std::int32_t last_id = -1;
  for (std::int64_t i = 0; i < points.n; ++i) {
    const auto c = frame.cell_of(points[i]);
    if (!GridFrame::inside(c)) {
      cell_of[i] = -1;
      continue;
    }
    const std::uint64_t key = GridFrame::pack(c);
    if (key != last_key) {
      const std::size_t before = table.size();
      last_id = table.insert(key);
      last_key = key;
      if (cells_out && table.size() != before) cells_out->push_back(c);
    }
    cell_of[i] = last_id;
  }
  return cell_of;
}

}  // namespace

QueryBlocks group_queries(const PointView& queries, const GridFrame& frame, int /*num_threads*/) {
  QueryBlocks blocks;
  CellTable table;
  const std::vector<std::int32_t> cell_of =
      assign_cells(queries, frame, table, &blocks.cells, static_cast<std::size_t>(queries.n / 4 + 16));
  const std::size_t ncells = table.size();
  std::vector<std::int64_t> start(ncells + 1, 0);
  for (std::int64_t i = 0; i < queries.n; ++i) {
    if (cell_of[i] >= 0) ++start[cell_of[i] + 1];
  }
  for (std::size_t c = 0; c < ncells; ++c) start[c + 1] += start[c];
  blocks.runs = start;
  blocks.order.resize(static_cast<std::size_t>(start[ncells]));
  for (std::int64_t i = 0; i < queries.n; ++i) {
    if (cell_of[i] >= 0) blocks.order[start[cell_of[i]]++] = i;
  }
  return blocks;
}

// ---------------------------------------------------------------- RadiusGrid

RadiusGrid::RadiusGrid(const PointView& points, double radius, bool keep_indices, int num_threads) {
  if (!(radius > 0.0) || !std::isfinite(radius)) {
    throw InvalidArgument("radius must be a positive finite number, got " + std::to_string(radius));
  }
  std::array<double, 3> lo, hi;
  {
    const int threads = resolve_threads(num_threads);
    (void)threads;
    GridFrame::bounds(points, lo, hi);
  }
  frame_ = GridFrame(radius, lo, hi);
  build(points, keep_indices);
}

RadiusGrid::RadiusGrid(const PointView& points, const GridFrame& frame, bool keep_indices, int /*num_threads*/)
    : frame_(frame) {
  build(points, keep_indices);
}

void RadiusGrid::build(const PointView& points, bool keep_indices) {
  if (points.n > std::numeric_limits<std::int32_t>::max()) {
    throw InvalidArgument("a RadiusGrid holds at most 2^31 - 1 points, got " + std::to_string(points.n));
  }
  const std::vector<std::int32_t> cell_of =
      assign_cells(points, frame_, table_, nullptr, static_cast<std::size_t>(points.n / 8 + 16));
  const std::size_t ncells = table_.size();
  cell_start_.assign(ncells + 1, 0);
  for (std::int64_t i = 0; i < points.n; ++i) {
    if (cell_of[i] < 0) {
      throw InvalidArgument("point outside the grid frame at row " + std::to_string(i));
    }
    ++cell_start_[cell_of[i] + 1];
  }
  for (std::size_t c = 0; c < ncells; ++c) cell_start_[c + 1] += cell_start_[c];
  std::vector<std::int32_t> cursor(cell_start_.begin(), cell_start_.end() - 1);
  xyz_.resize(static_cast<std::size_t>(points.n) * 3);
  if (keep_indices) original_.resize(static_cast<std::size_t>(points.n));
  for (std::int64_t i = 0; i < points.n; ++i) {
    const std::int32_t slot = cursor[cell_of[i]]++;
    const float* p = points[i];
    float* dst = &xyz_[static_cast<std::size_t>(slot) * 3];
    dst[0] = p[0];
    dst[1] = p[1];
    dst[2] = p[2];
    if (keep_indices) original_[slot] = static_cast<std::int32_t>(i);
  }
}

void RadiusGrid::neighbor_cells(const std::array<std::int64_t, 3>& cell, std::vector<CellRange>& out) const {
  if (table_.size() == 0) return;
  for (std::int64_t dx = -1; dx <= 1; ++dx) {
    for (std::int64_t dy = -1; dy <= 1; ++dy) {
      for (std::int64_t dz = -1; dz <= 1; ++dz) {
        const std::array<std::int64_t, 3> c{cell[0] + dx, cell[1] + dy, cell[2] + dz};
        if (!GridFrame::inside(c)) continue;
        const std::int32_t id = table_.find(GridFrame::pack(c));
        if (id < 0) continue;
        out.push_back(CellRange{cell_start_[id], cell_start_[id + 1], c});
      }
    }
  }
}

std::int32_t RadiusGrid::count_in(const float* q, const std::vector<CellRange>& cells) const {
  const double r2 = frame_.radius() * frame_.radius();
  const double qx = q[0], qy = q[1], qz = q[2];
  std::int32_t n = 0;
  for (const CellRange& range : cells) {
    if (frame_.min_dist2(q, range.cell) >= r2) continue;
    const float* p = &xyz_[static_cast<std::size_t>(range.begin) * 3];
    for (std::int32_t j = range.begin; j < range.end; ++j, p += 3) {
      const double dx = static_cast<double>(p[0]) - qx;
      const double dy = static_cast<double>(p[1]) - qy;
      const double dz = static_cast<double>(p[2]) - qz;
      n += (dx * dx + dy * dy + dz * dz) < r2;
    }
  }
  return n;
}

void RadiusGrid::count(const PointView& queries, std::int32_t* out, int num_threads) const {
  std::fill(out, out + queries.n, 0);
  const QueryBlocks blocks = group_queries(queries, frame_, num_threads);
  const std::int64_t nruns = static_cast<std::int64_t>(blocks.cells.size());
#pragma omp parallel num_threads(resolve_threads(num_threads))
  {
    std::vector<CellRange> cells;
#pragma omp for schedule(dynamic, 64)
    for (std::int64_t r = 0; r < nruns; ++r) {
      cells.clear();
      neighbor_cells(blocks.cells[r], cells);
      for (std::int64_t k = blocks.runs[r]; k < blocks.runs[r + 1]; ++k) {
        const std::int64_t i = blocks.order[k];
        out[i] = count_in(queries[i], cells);
      }
    }
  }
}

NeighborLists RadiusGrid::search(const PointView& queries, int num_threads) const {
  if (original_.empty() && size() > 0) {
    throw InvalidArgument("this RadiusGrid was built without indices; rebuild with keep_indices=true");
  }
  const double r2 = frame_.radius() * frame_.radius();
  const QueryBlocks blocks = group_queries(queries, frame_, num_threads);
  const std::int64_t nruns = static_cast<std::int64_t>(blocks.cells.size());
  // Per-query lists first, then one CSR copy in the caller's order.
  std::vector<std::vector<std::int64_t>> found(static_cast<std::size_t>(queries.n));
#pragma omp parallel num_threads(resolve_threads(num_threads))
  {
    std::vector<CellRange> cells;
#pragma omp for schedule(dynamic, 64)
    for (std::int64_t r = 0; r < nruns; ++r) {
      cells.clear();
      neighbor_cells(blocks.cells[r], cells);
      for (std::int64_t k = blocks.runs[r]; k < blocks.runs[r + 1]; ++k) {
        const std::int64_t i = blocks.order[k];
        const float* q = queries[i];
        std::vector<std::int64_t>& list = found[i];
        for (const CellRange& range : cells) {
          if (frame_.min_dist2(q, range.cell) >= r2) continue;
          for (std::int32_t j = range.begin; j < range.end; ++j) {
            const float* p = &xyz_[static_cast<std::size_t>(j) * 3];
            const double dx = static_cast<double>(p[0]) - q[0];
            const double dy = static_cast<double>(p[1]) - q[1];
            const double dz = static_cast<double>(p[2]) - q[2];
            if (dx * dx + dy * dy + dz * dz < r2) list.push_back(original_[j]);
          }
        }
        std::sort(list.begin(), list.end());
      }
    }
  }
  NeighborLists result;
  result.offsets.resize(static_cast<std::size_t>(queries.n) + 1, 0);
  for (std::int64_t i = 0; i < queries.n; ++i) {
    result.offsets[i + 1] = result.offsets[i] + static_cast<std::int64_t>(found[i].size());
  }
  result.indices.resize(static_cast<std::size_t>(result.offsets.back()));
#pragma omp parallel for schedule(static) num_threads(resolve_threads(num_threads))
  for (std::int64_t i = 0; i < queries.n; ++i) {
    std::copy(found[i].begin(), found[i].end(), result.indices.begin() + result.offsets[i]);
  }
  return result;
}

std::size_t RadiusGrid::memory_bytes() const {
  return xyz_.capacity() * sizeof(float) + original_.capacity() * sizeof(std::int32_t) +
         cell_start_.capacity() * sizeof(std::int32_t) + table_.memory_bytes();
}

}  // namespace rote
