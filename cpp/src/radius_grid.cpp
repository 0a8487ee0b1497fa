#include "rote/radius_grid.hpp"

#include <omp.h>
#include <stdlib.h>

#include <algorithm>
#include <limits>
#include <memory>
#include <new>
#include <numeric>
#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace rote {

void* allocate_large(std::size_t bytes) {
  constexpr std::size_t kHugePage = std::size_t(2) << 20;
  void* p = nullptr;
  if (posix_memalign(&p, kHugePage, bytes) != 0) throw std::bad_alloc();
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  madvise(p, bytes / kHugePage * kHugePage, MADV_HUGEPAGE);  // a hint: failure only costs speed
#endif
  return p;
}

void free_large(void* p) noexcept { free(p); }

namespace {
// Cells are 2r (1 + margin): rounding in the cell computation can then never
// move a neighbour outside the 2 x 2 x 2 cells a query looks at.
constexpr double kCellMargin = 1e-5;
// Tiles of 16^3 cells are the unit of the parallel build.
constexpr int kTileBits = 4;
constexpr int kTileCells = 1 << (3 * kTileBits);  // 4096
constexpr std::int64_t kTileMask = (1 << kTileBits) - 1;
}  // namespace

// ---------------------------------------------------------------- GridFrame

GridFrame::GridFrame(double edge, const std::array<double, 3>& lo, const std::array<double, 3>& hi)
    : edge_(edge), inv_edge_(1.0 / edge), hi_(hi) {
  for (int a = 0; a < 3; ++a) origin_[a] = lo[a] - edge;
  check_span();
}

GridFrame GridFrame::halved() const {
  GridFrame f = *this;
  f.edge_ = edge_ / 2.0;
  f.inv_edge_ = 1.0 / f.edge_;
  f.check_span();
  return f;
}

void GridFrame::check_span() const {
  for (int a = 0; a < 3; ++a) {
    const double span = (hi_[a] - origin_[a]) * inv_edge_ + 2.0;
    if (!(span < static_cast<double>(kCellsPerAxis))) {
      throw InvalidArgument("the cloud spans " + std::to_string(hi_[a] - origin_[a]) +
                            " m along one axis, more than 2^21 grid cells of " + std::to_string(edge_) +
                            " m; use a larger radius, split the cloud, or use KDTree");
    }
  }
}

void GridFrame::bounds(const std::vector<PointView>& clouds, std::array<double, 3>& lo, std::array<double, 3>& hi,
                       int num_threads) {
  float l[3] = {std::numeric_limits<float>::infinity(), std::numeric_limits<float>::infinity(),
                std::numeric_limits<float>::infinity()};
  float h[3] = {-l[0], -l[1], -l[2]};
  bool any = false;
  for (const PointView& points : clouds) {
    if (points.n == 0) continue;
    any = true;
#pragma omp parallel for reduction(min : l[ : 3]) reduction(max : h[ : 3]) schedule(static) \
    num_threads(resolve_threads(num_threads)) if (points.n > 65536)
    for (std::int64_t i = 0; i < points.n; ++i) {
      const float* p = points[i];
      for (int a = 0; a < 3; ++a) {
        l[a] = std::min(l[a], p[a]);
        h[a] = std::max(h[a], p[a]);
      }
    }
  }
  for (int a = 0; a < 3; ++a) {
    lo[a] = any ? l[a] : 0.0;
    hi[a] = any ? h[a] : 0.0;
  }
}

// ---------------------------------------------------------------- CellTable

void CellTable::reserve(std::size_t expected) {
  std::size_t cap = 16;
  while (cap < 2 * expected) cap <<= 1;
  slots_.assign(cap, Slot{kEmpty, -1, 0});
  mask_ = cap - 1;
  size_ = 0;
}

void CellTable::grow() {
  std::vector<Slot> old;
  old.swap(slots_);
  const std::size_t cap = old.size() * 2;
  slots_.assign(cap, Slot{kEmpty, -1, 0});
  mask_ = cap - 1;
  for (const Slot& o : old) {
    if (o.key == kEmpty) continue;
    std::size_t s = hash(o.key) & mask_;
    while (slots_[s].key != kEmpty) s = (s + 1) & mask_;
    slots_[s] = o;
  }
}

std::int32_t CellTable::insert(std::uint64_t key) {
  if (slots_.empty()) reserve(16);
  std::size_t s = hash(key) & mask_;
  while (true) {
    if (slots_[s].key == key) return slots_[s].id;
    if (slots_[s].key == kEmpty) break;
    s = (s + 1) & mask_;
  }
  if (2 * (size_ + 1) > slots_.size()) {
    grow();
    return insert(key);
  }
  slots_[s] = Slot{key, static_cast<std::int32_t>(size_), 0};
  return static_cast<std::int32_t>(size_++);
}

void CellTable::insert_unique_concurrent(std::uint64_t key, std::int32_t id) {
  std::size_t s = hash(key) & mask_;
  while (true) {
    std::uint64_t expected = kEmpty;
    if (__atomic_compare_exchange_n(&slots_[s].key, &expected, key, false, __ATOMIC_RELAXED, __ATOMIC_RELAXED)) {
      slots_[s].id = id;
      return;
    }
    s = (s + 1) & mask_;
  }
}

// ---------------------------------------------------------------- grouping

namespace {
// Spreads the low 21 bits of v so that bit i moves to bit 3i.
std::uint64_t spread_bits(std::uint64_t v) {
  v &= 0x1fffff;
  v = (v | v << 32) & 0x1f00000000ffffull;
  v = (v | v << 16) & 0x1f0000ff0000ffull;
  v = (v | v << 8) & 0x100f00f00f00f00full;
  v = (v | v << 4) & 0x10c30c30c30c30c3ull;
  v = (v | v << 2) & 0x1249249249249249ull;
  return v;
}
std::uint64_t morton_code(const Cell& c) {
  return spread_bits(std::uint64_t(c[0])) << 2 | spread_bits(std::uint64_t(c[1])) << 1 |
         spread_bits(std::uint64_t(c[2]));
}
}  // namespace

QueryGroups group_queries(const PointView& queries, const GridFrame& frame) {
  QueryGroups groups;
  if (queries.n == 0) {
    groups.runs.push_back(0);
    return groups;
  }
  // Hash queries to their cell (sequential: queries are few compared with
  // the indexed points), then counting-sort them by cell.
  CellTable table;
  table.reserve(static_cast<std::size_t>(queries.n / 4 + 16));
  std::vector<std::int32_t> cell_of(static_cast<std::size_t>(queries.n));
  std::vector<std::uint64_t> keys;
  std::uint64_t last_key = CellTable::kEmpty;
  std::int32_t last_id = -1;
  for (std::int64_t i = 0; i < queries.n; ++i) {
    const Cell c = frame.cell_of(queries[i]);
    if (!GridFrame::inside(c)) {
      cell_of[i] = -1;
      continue;
    }
    const std::uint64_t key = GridFrame::pack(c);
    if (key != last_key) {
      const std::size_t before = table.size();
      last_id = table.insert(key);
      last_key = key;
      if (table.size() != before) keys.push_back(key);
    }
    cell_of[i] = last_id;
  }
  // Spatial order of the groups: along a Morton (Z-order) curve, so that
  // consecutive groups are close in all three axes and share cells.
  const std::size_t ngroups = keys.size();
  std::vector<std::uint64_t> morton(ngroups);
  for (std::size_t g = 0; g < ngroups; ++g) morton[g] = morton_code(GridFrame::unpack(keys[g]));
  std::vector<std::int32_t> by_key(ngroups);
  std::iota(by_key.begin(), by_key.end(), 0);
  std::sort(by_key.begin(), by_key.end(), [&](std::int32_t a, std::int32_t b) { return morton[a] < morton[b]; });
  std::vector<std::int32_t> rank(ngroups);
  for (std::size_t g = 0; g < ngroups; ++g) rank[by_key[g]] = static_cast<std::int32_t>(g);
  groups.runs.assign(ngroups + 1, 0);
  groups.cells.resize(ngroups);
  for (std::size_t g = 0; g < ngroups; ++g) groups.cells[g] = GridFrame::unpack(keys[by_key[g]]);
  for (std::int64_t i = 0; i < queries.n; ++i) {
    if (cell_of[i] >= 0) ++groups.runs[rank[cell_of[i]] + 1];
  }
  for (std::size_t g = 0; g < ngroups; ++g) groups.runs[g + 1] += groups.runs[g];
  std::vector<std::int64_t> cursor(groups.runs.begin(), groups.runs.end() - 1);
  groups.order.resize(static_cast<std::size_t>(groups.runs[ngroups]));
  for (std::int64_t i = 0; i < queries.n; ++i) {
    if (cell_of[i] >= 0) groups.order[cursor[rank[cell_of[i]]]++] = i;
  }
  return groups;
}

// ---------------------------------------------------------------- CellIndex

CellIndex::CellIndex(const std::vector<PointView>& sets, double radius, bool keep_indices, int num_threads)
    : radius_(radius), r2_(radius * radius), num_sets_(static_cast<int>(sets.size())) {
  if (!(radius > 0.0) || !std::isfinite(radius)) {
    throw InvalidArgument("radius must be a positive finite number, got " + std::to_string(radius));
  }
  if (sets.empty()) throw InvalidArgument("a CellIndex needs at least one point set");
  std::int64_t total = 0;
  for (const PointView& s : sets) total += s.n;
  if (total >= std::numeric_limits<std::int32_t>::max()) {
    throw InvalidArgument("an index holds fewer than 2^31 points, got " + std::to_string(total));
  }
  r2_inner_ = static_cast<float>(r2_ * (1.0 - 1e-5));
  r2_outer_ = static_cast<float>(r2_ * (1.0 + 1e-5));
  std::array<double, 3> lo, hi;
  GridFrame::bounds(sets, lo, hi, num_threads);
  frame_ = GridFrame(2.0 * radius * (1.0 + kCellMargin), lo, hi);
  groups_ = frame_.halved();
  build(sets, lo, hi, keep_indices, num_threads);
}

namespace {

// Tile ids: a dense box of tiles when it is small (the usual case: a city
// block or a route), else a hash table filled by a sequential pre-pass.
// Ids follow tile-key order either way, so the layout is deterministic.
class TileMap {
 public:
  static constexpr std::int64_t kMaxDense = std::int64_t(1) << 18;

  TileMap(const Cell& lo, const Cell& hi) : lo_(lo) {
    for (int a = 0; a < 3; ++a) dims_[a] = hi[a] - lo[a] + 1;
    dense_ = dims_[0] * dims_[1] * dims_[2] <= kMaxDense;
  }
  bool dense() const { return dense_; }
  std::int64_t size() const {
    return dense_ ? dims_[0] * dims_[1] * dims_[2] : static_cast<std::int64_t>(keys_.size());
  }
  // Sparse mode: registers every tile (call for each point, then finish()).
  void add(const Cell& tile) {
    const std::uint64_t key = GridFrame::pack(tile);
    if (key != last_) {
      last_ = key;
      const std::size_t before = table_.size();
      table_.insert(key);
      if (table_.size() != before) keys_.push_back(key);
    }
  }
  void finish() {
    std::sort(keys_.begin(), keys_.end());
    table_.reserve(keys_.size());
    for (std::uint64_t k : keys_) table_.insert(k);
  }
  std::int32_t id(const Cell& tile) const {
    if (dense_) {
      return static_cast<std::int32_t>(((tile[0] - lo_[0]) * dims_[1] + (tile[1] - lo_[1])) * dims_[2] +
                                       (tile[2] - lo_[2]));
    }
    return table_.find(GridFrame::pack(tile));
  }
  Cell tile(std::int64_t id) const {
    if (!dense_) return GridFrame::unpack(keys_[id]);
    return Cell{lo_[0] + id / (dims_[1] * dims_[2]), lo_[1] + (id / dims_[2]) % dims_[1], lo_[2] + id % dims_[2]};
  }

 private:
  Cell lo_;
  std::array<std::int64_t, 3> dims_;
  bool dense_;
  CellTable table_;
  std::vector<std::uint64_t> keys_;
  std::uint64_t last_ = CellTable::kEmpty;
};

}  // namespace

void CellIndex::build(const std::vector<PointView>& sets, const std::array<double, 3>& lo,
                      const std::array<double, 3>& hi, bool keep_indices, int num_threads) {
  const int S = num_sets_;
  std::vector<std::int64_t> set_offset(S + 1, 0);
  for (int s = 0; s < S; ++s) set_offset[s + 1] = set_offset[s] + sets[s].n;
  const std::int64_t total = set_offset[S];
  const int threads = std::max<int>(1, std::min<std::int64_t>(resolve_threads(num_threads), total / 65536 + 1));

  // Global point g (0 <= g < total) is row g - set_offset[s] of set s; `s`
  // is a cursor that only moves forward within a chunk.
  auto point_at = [&](std::int64_t g, int& s) -> const float* {
    while (g >= set_offset[s + 1]) ++s;
    return sets[s][g - set_offset[s]];
  };
  auto tile_of = [](const Cell& c) { return Cell{c[0] >> kTileBits, c[1] >> kTileBits, c[2] >> kTileBits}; };
  auto cell_in_tile = [](const Cell& c) {
    return static_cast<std::uint16_t>(((c[0] & kTileMask) << (2 * kTileBits)) | ((c[1] & kTileMask) << kTileBits) |
                                      (c[2] & kTileMask));
  };

  // lo and hi are float32 values (the bounds of float32 clouds).
  const float flo[3] = {float(lo[0]), float(lo[1]), float(lo[2])};
  const float fhi[3] = {float(hi[0]), float(hi[1]), float(hi[2])};
  TileMap tiles(tile_of(frame_.cell_of(flo)), tile_of(frame_.cell_of(fhi)));
  if (!tiles.dense()) {
    int s = 0;
    for (std::int64_t g = 0; g < total; ++g) tiles.add(tile_of(frame_.cell_of(point_at(g, s))));
    tiles.finish();
  }
  const std::int64_t ntiles = tiles.size();

  // Pass 1: per-chunk tile histograms. (One loop iteration per chunk, so the
  // layout never depends on how many threads OpenMP actually grants.)
  std::vector<std::int64_t> chunk(threads + 1);
  for (int t = 0; t <= threads; ++t) chunk[t] = total * t / threads;
  std::vector<std::vector<std::int64_t>> cursor(threads);
#pragma omp parallel for schedule(static, 1) num_threads(threads)
  for (int t = 0; t < threads; ++t) {
    std::vector<std::int64_t>& count = cursor[t];
    count.assign(static_cast<std::size_t>(ntiles), 0);
    int s = 0;
    for (std::int64_t g = chunk[t]; g < chunk[t + 1]; ++g) ++count[tiles.id(tile_of(frame_.cell_of(point_at(g, s))))];
  }
  // Write cursors per (chunk, tile): chunks in order within each tile keep
  // the scatter stable (set order, then row order).
  std::vector<std::int64_t> tile_start(static_cast<std::size_t>(ntiles) + 1, 0);
  for (std::int64_t k = 0; k < ntiles; ++k) {
    std::int64_t at = tile_start[k];
    for (int t = 0; t < threads; ++t) {
      const std::int64_t n = cursor[t][k];
      cursor[t][k] = at;
      at += n;
    }
    tile_start[k + 1] = at;
  }

  // Pass 2: scatter the points to tile order, straight into the final
  // coordinate arrays, with each point's cell within its tile and its set.
  x_.resize(static_cast<std::size_t>(total));
  y_.resize(static_cast<std::size_t>(total));
  z_.resize(static_cast<std::size_t>(total));
  if (keep_indices) original_.resize(static_cast<std::size_t>(total));
  struct CellAndSet {
    std::uint16_t cell;  // cell within the tile
    std::uint16_t set;
  };
  UninitializedVector<CellAndSet> label(static_cast<std::size_t>(total));
#pragma omp parallel for schedule(static, 1) num_threads(threads)
  for (int t = 0; t < threads; ++t) {
    std::vector<std::int64_t>& cur = cursor[t];
    int s = 0;
    for (std::int64_t g = chunk[t]; g < chunk[t + 1]; ++g) {
      const float* p = point_at(g, s);
      const Cell c = frame_.cell_of(p);
      const std::int64_t at = cur[tiles.id(tile_of(c))]++;
      x_[at] = p[0];
      y_[at] = p[1];
      z_[at] = p[2];
      label[at] = CellAndSet{cell_in_tile(c), static_cast<std::uint16_t>(s)};
      if (keep_indices) original_[at] = static_cast<std::int32_t>(g - set_offset[s]);
    }
  }
  cursor.clear();

  // Pass 3: within each tile (a cache-sized problem), a stable counting sort
  // by cell through a per-thread copy of the tile; record each non-empty cell
  // and where each set starts in it.
  std::vector<std::vector<std::uint64_t>> cell_keys(static_cast<std::size_t>(ntiles));
  std::vector<std::vector<std::int32_t>> cell_sets(static_cast<std::size_t>(ntiles));
#pragma omp parallel num_threads(threads)
  {
    std::vector<std::int32_t> count(kTileCells + 1);
    std::vector<std::int32_t> rank_of_cell(kTileCells);
    std::vector<std::int32_t> set_count;
    UninitializedVector<float> tx, ty, tz;
    UninitializedVector<std::int32_t> trow;
    UninitializedVector<CellAndSet> tlabel;
#pragma omp for schedule(dynamic, 4)
    for (std::int64_t k = 0; k < ntiles; ++k) {
      const std::int64_t b = tile_start[k], e = tile_start[k + 1];
      if (b == e) continue;
      const std::size_t n = static_cast<std::size_t>(e - b);
      tx.assign(x_.begin() + b, x_.begin() + e);
      ty.assign(y_.begin() + b, y_.begin() + e);
      tz.assign(z_.begin() + b, z_.begin() + e);
      tlabel.assign(label.begin() + b, label.begin() + e);
      if (keep_indices) trow.assign(original_.begin() + b, original_.begin() + e);
      std::fill(count.begin(), count.end(), 0);
      for (std::size_t i = 0; i < n; ++i) ++count[tlabel[i].cell + 1];
      const Cell tile = tiles.tile(k);
      std::vector<std::uint64_t>& keys = cell_keys[k];
      std::int32_t ranked = 0;
      for (int c = 0; c < kTileCells; ++c) {
        rank_of_cell[c] = count[c + 1] ? ranked++ : -1;
        if (count[c + 1]) {
          keys.push_back(GridFrame::pack(Cell{(tile[0] << kTileBits) | (c >> (2 * kTileBits)),
                                              (tile[1] << kTileBits) | ((c >> kTileBits) & kTileMask),
                                              (tile[2] << kTileBits) | (c & kTileMask)}));
        }
        count[c + 1] += count[c];
      }
      set_count.assign(keys.size() * S, 0);
      for (std::size_t i = 0; i < n; ++i) {
        const CellAndSet l = tlabel[i];
        const std::int64_t at = b + count[l.cell]++;
        x_[at] = tx[i];
        y_[at] = ty[i];
        z_[at] = tz[i];
        if (keep_indices) original_[at] = trow[i];
        ++set_count[static_cast<std::size_t>(rank_of_cell[l.cell]) * S + l.set];
      }
      std::vector<std::int32_t>& starts = cell_sets[k];
      starts.resize(set_count.size());
      std::int32_t at = static_cast<std::int32_t>(b);
      for (std::size_t j = 0; j < set_count.size(); ++j) {
        starts[j] = at;
        at += set_count[j];
      }
    }
  }
  label = UninitializedVector<CellAndSet>();

  // Pass 4: global cell ids (tile order), set starts and the hash table.
  std::vector<std::int64_t> first_cell(static_cast<std::size_t>(ntiles) + 1, 0);
  for (std::int64_t k = 0; k < ntiles; ++k) first_cell[k + 1] = first_cell[k] + cell_keys[k].size();
  const std::int64_t ncells = first_cell[ntiles];
  set_start_.resize(static_cast<std::size_t>(ncells) * S + 1);
  set_start_[static_cast<std::size_t>(ncells) * S] = static_cast<std::int32_t>(total);
  table_.reserve(static_cast<std::size_t>(ncells));
#pragma omp parallel for schedule(dynamic, 4) num_threads(threads)
  for (std::int64_t k = 0; k < ntiles; ++k) {
    std::copy(cell_sets[k].begin(), cell_sets[k].end(), set_start_.begin() + first_cell[k] * S);
    for (std::size_t j = 0; j < cell_keys[k].size(); ++j) {
      table_.insert_unique_concurrent(cell_keys[k][j], static_cast<std::int32_t>(first_cell[k] + j));
    }
  }
  table_.set_size(static_cast<std::size_t>(ncells));
}

void CellIndex::collect_in(const float* q, std::int32_t id, int s, std::vector<std::int64_t>& out) const {
  const std::int32_t begin = set_start_[static_cast<std::size_t>(id) * num_sets_ + s];
  const std::int32_t end = set_start_[static_cast<std::size_t>(id) * num_sets_ + s + 1];
  for (std::int32_t j = begin; j < end; ++j) {
    const double dx = static_cast<double>(x_[j]) - q[0];
    const double dy = static_cast<double>(y_[j]) - q[1];
    const double dz = static_cast<double>(z_[j]) - q[2];
    if (dx * dx + dy * dy + dz * dz < r2_) out.push_back(original_[j]);
  }
}

std::size_t CellIndex::memory_bytes() const {
  return (x_.capacity() + y_.capacity() + z_.capacity()) * sizeof(float) + original_.capacity() * sizeof(std::int32_t) +
         set_start_.capacity() * sizeof(std::int32_t) + table_.memory_bytes();
}

// ---------------------------------------------------------------- RadiusGrid

RadiusGrid::RadiusGrid(const PointView& points, double radius, bool keep_indices, int num_threads)
    : index_(std::vector<PointView>{points}, radius, keep_indices, num_threads), keep_indices_(keep_indices) {}

void RadiusGrid::count(const PointView& queries, std::int32_t* out, int num_threads) const {
  std::fill(out, out + queries.n, 0);
  index_.for_each_query(queries, num_threads,
                        [&](std::int64_t row, const float* q, const std::vector<FoundCell>& cells) {
                          std::int32_t n = 0;
                          for (const FoundCell& c : cells) {
                            if (index_.may_reach(q, c.cell)) n += index_.count_in(q, c.id, 0);
                          }
                          out[row] = n;
                        });
}

NeighborLists RadiusGrid::search(const PointView& queries, int num_threads) const {
  if (!keep_indices_) {
    throw InvalidArgument("this RadiusGrid was built without indices; rebuild with keep_indices=true");
  }
  std::vector<std::vector<std::int64_t>> found(static_cast<std::size_t>(queries.n));
  index_.for_each_query(queries, num_threads,
                        [&](std::int64_t row, const float* q, const std::vector<FoundCell>& cells) {
                          std::vector<std::int64_t>& list = found[row];
                          for (const FoundCell& c : cells) {
                            if (index_.may_reach(q, c.cell)) index_.collect_in(q, c.id, 0, list);
                          }
                          std::sort(list.begin(), list.end());
                        });
  return flatten(std::move(found), num_threads);
}

}  // namespace rote
