#include "rote/sparse_conv.hpp"

#include <algorithm>
#include <limits>
#include <string>

#include "rote/radius_grid.hpp"

namespace rote {

namespace {

constexpr std::int64_t kMaxKernelVolume = 4096;

// Sites are hashed by their linear index ((b * dz + z) * dy + y) * dx + x,
// which increases with (b, z, y, x) in lexicographic order.
struct Lattice {
  std::int64_t batch_size;
  Dims3 shape;

  std::int64_t key(std::int64_t b, std::int64_t z, std::int64_t y, std::int64_t x) const {
    return ((b * shape[0] + z) * shape[1] + y) * shape[2] + x;
  }
  void unpack(std::int64_t key, std::int32_t* out) const {
    out[3] = static_cast<std::int32_t>(key % shape[2]);
    key /= shape[2];
    out[2] = static_cast<std::int32_t>(key % shape[1]);
    key /= shape[1];
    out[1] = static_cast<std::int32_t>(key % shape[0]);
    out[0] = static_cast<std::int32_t>(key / shape[0]);
  }
};

Lattice make_lattice(std::int64_t batch_size, const Dims3& shape, const char* what) {
  if (batch_size < 1) throw InvalidArgument(std::string(what) + ": batch_size must be at least 1");
  double cells = double(batch_size);
  for (int a = 0; a < 3; ++a) {
    if (shape[a] < 1 || shape[a] > std::numeric_limits<std::int32_t>::max()) {
      throw InvalidArgument(std::string(what) + ": spatial shape entries must be in [1, 2^31 - 1]");
    }
    cells *= double(shape[a]);
  }
  if (cells >= 4.0e18) throw InvalidArgument(std::string(what) + ": batch_size x spatial shape exceeds 2^61 cells");
  return Lattice{batch_size, shape};
}

std::int64_t kernel_volume(const Dims3& kernel) {
  std::int64_t volume = 1;
  for (int a = 0; a < 3; ++a) {
    if (kernel[a] < 1) throw InvalidArgument("kernel size entries must be at least 1");
    volume *= kernel[a];
    if (volume > kMaxKernelVolume) throw InvalidArgument("kernel has more than 4096 offsets");
  }
  return volume;
}

// Checks the sites and hashes them: row i gets id i.
CellTable index_sites(const SparseSites& sites, const Lattice& lat) {
  if (sites.m < 0 || sites.m > std::numeric_limits<std::int32_t>::max()) {
    throw InvalidArgument("number of sites must be in [0, 2^31 - 1]");
  }
  CellTable table;
  table.reserve(static_cast<std::size_t>(sites.m));
  for (std::int64_t i = 0; i < sites.m; ++i) {
    const std::int32_t* s = sites.indices + 4 * i;
    if (s[0] < 0 || s[0] >= lat.batch_size) {
      throw InvalidArgument("indices row " + std::to_string(i) + ": batch index " + std::to_string(s[0]) +
                            " is outside [0, batch_size)");
    }
    for (int a = 0; a < 3; ++a) {
      if (s[a + 1] < 0 || s[a + 1] >= lat.shape[a]) {
        throw InvalidArgument("indices row " + std::to_string(i) + ": coordinate " + std::to_string(s[a + 1]) +
                              " is outside the spatial shape");
      }
    }
    const std::int32_t id = table.insert(static_cast<std::uint64_t>(lat.key(s[0], s[1], s[2], s[3])));
    if (id != i) {
      throw InvalidArgument("indices rows " + std::to_string(id) + " and " + std::to_string(i) + " are the same site");
    }
  }
  return table;
}

// partner is (rows, volume): partner[r * volume + k] is the row paired with
// row r at offset k, or -1. Rows r are outputs (row_is_output) or inputs.
// Pairs of each offset come out in increasing r.
RuleBook compact(const std::vector<std::int32_t>& partner, std::int64_t rows, std::int64_t volume, bool row_is_output,
                 int threads) {
  RuleBook book;
  book.kernel_volume = volume;
  book.offsets.assign(static_cast<std::size_t>(volume + 1), 0);
#pragma omp parallel for schedule(static) num_threads(threads)
  for (std::int64_t k = 0; k < volume; ++k) {
    std::int64_t count = 0;
    for (std::int64_t r = 0; r < rows; ++r) count += partner[r * volume + k] >= 0;
    book.offsets[k + 1] = count;
  }
  for (std::int64_t k = 0; k < volume; ++k) book.offsets[k + 1] += book.offsets[k];
  book.in_rows.resize(static_cast<std::size_t>(book.offsets[volume]));
  book.out_rows.resize(book.in_rows.size());
#pragma omp parallel for schedule(static) num_threads(threads)
  for (std::int64_t k = 0; k < volume; ++k) {
    std::int64_t at = book.offsets[k];
    for (std::int64_t r = 0; r < rows; ++r) {
      const std::int32_t p = partner[r * volume + k];
      if (p < 0) continue;
      book.in_rows[at] = row_is_output ? p : static_cast<std::int32_t>(r);
      book.out_rows[at] = row_is_output ? static_cast<std::int32_t>(r) : p;
      ++at;
    }
  }
  return book;
}

}  // namespace

Dims3 conv_output_shape(const Dims3& shape, const Dims3& kernel, const Dims3& stride, const Dims3& padding) {
  Dims3 out{};
  for (int a = 0; a < 3; ++a) {
    if (kernel[a] < 1) throw InvalidArgument("kernel size entries must be at least 1");
    if (stride[a] < 1) throw InvalidArgument("stride entries must be at least 1");
    if (padding[a] < 0) throw InvalidArgument("padding entries must be non-negative");
    if (shape[a] < 1) throw InvalidArgument("spatial shape entries must be at least 1");
    const std::int64_t span = shape[a] + 2 * padding[a] - kernel[a];
    if (span < 0) throw InvalidArgument("kernel is larger than the padded spatial shape");
    out[a] = span / stride[a] + 1;
  }
  return out;
}

RuleBook submanifold_rules(const SparseSites& sites, const Dims3& kernel, int num_threads) {
  const Lattice lat = make_lattice(sites.batch_size, sites.shape, "submanifold conv");
  const std::int64_t volume = kernel_volume(kernel);
  for (int a = 0; a < 3; ++a) {
    if (kernel[a] % 2 == 0) throw InvalidArgument("submanifold conv needs an odd kernel size");
  }
  const CellTable table = index_sites(sites, lat);
  const std::int64_t m = sites.m;
  std::vector<std::int32_t> partner(static_cast<std::size_t>(m * volume));
  const int threads = threads_for(4.0 * double(m) * double(volume), num_threads);
#pragma omp parallel for schedule(static) num_threads(threads)
  for (std::int64_t o = 0; o < m; ++o) {
    const std::int32_t* s = sites.indices + 4 * o;
    std::int32_t* row = partner.data() + o * volume;
    for (std::int64_t iz = 0; iz < kernel[0]; ++iz) {
      const std::int64_t z = s[1] + iz - kernel[0] / 2;
      for (std::int64_t iy = 0; iy < kernel[1]; ++iy) {
        const std::int64_t y = s[2] + iy - kernel[1] / 2;
        for (std::int64_t ix = 0; ix < kernel[2]; ++ix) {
          const std::int64_t x = s[3] + ix - kernel[2] / 2;
          const bool inside = z >= 0 && z < lat.shape[0] && y >= 0 && y < lat.shape[1] && x >= 0 && x < lat.shape[2];
          *row++ = inside ? table.find(static_cast<std::uint64_t>(lat.key(s[0], z, y, x))) : -1;
        }
      }
    }
  }
  return compact(partner, m, volume, /*row_is_output=*/true, threads);
}

StridedRules strided_rules(const SparseSites& sites, const Dims3& kernel, const Dims3& stride, const Dims3& padding,
                           int num_threads) {
  const Lattice lat = make_lattice(sites.batch_size, sites.shape, "sparse conv");
  const std::int64_t volume = kernel_volume(kernel);
  StridedRules result;
  result.out_shape = conv_output_shape(sites.shape, kernel, stride, padding);
  const Lattice out_lat = make_lattice(sites.batch_size, result.out_shape, "sparse conv output");
  index_sites(sites, lat);  // validation only
  const std::int64_t m = sites.m;

  // Output cell key reached by each (input, offset), or -1.
  std::vector<std::int64_t> reach(static_cast<std::size_t>(m * volume));
  const int threads = threads_for(4.0 * double(m) * double(volume), num_threads);
#pragma omp parallel for schedule(static) num_threads(threads)
  for (std::int64_t i = 0; i < m; ++i) {
    const std::int32_t* s = sites.indices + 4 * i;
    std::int64_t* row = reach.data() + i * volume;
    for (std::int64_t k = 0; k < volume; ++k) {
      const std::int64_t off[3] = {k / (kernel[1] * kernel[2]), (k / kernel[2]) % kernel[1], k % kernel[2]};
      std::int64_t o[3];
      bool hit = true;
      for (int a = 0; a < 3 && hit; ++a) {
        const std::int64_t t = s[a + 1] + padding[a] - off[a];  // = o * stride
        hit = t >= 0 && t % stride[a] == 0 && t / stride[a] < result.out_shape[a];
        o[a] = hit ? t / stride[a] : 0;
      }
      row[k] = hit ? out_lat.key(s[0], o[0], o[1], o[2]) : -1;
    }
  }

  // Distinct output cells, sorted, then numbered in that order.
  std::vector<std::int64_t> keys;
  {
    CellTable seen;
    seen.reserve(static_cast<std::size_t>(std::min<std::int64_t>(m * volume, 1 << 20)));
    for (const std::int64_t key : reach) {
      if (key < 0) continue;
      const std::size_t before = seen.size();
      seen.insert(static_cast<std::uint64_t>(key));
      if (seen.size() != before) keys.push_back(key);
    }
  }
  std::sort(keys.begin(), keys.end());
  if (keys.size() > static_cast<std::size_t>(std::numeric_limits<std::int32_t>::max())) {
    throw InvalidArgument("sparse conv: more than 2^31 - 1 output sites");
  }
  CellTable out_table;
  out_table.reserve(keys.size());
  for (const std::int64_t key : keys) out_table.insert(static_cast<std::uint64_t>(key));
  result.num_out = static_cast<std::int64_t>(keys.size());
  result.out_indices.resize(static_cast<std::size_t>(4 * result.num_out));
  for (std::int64_t j = 0; j < result.num_out; ++j) out_lat.unpack(keys[j], result.out_indices.data() + 4 * j);

  std::vector<std::int32_t> partner(reach.size());
#pragma omp parallel for schedule(static) num_threads(threads)
  for (std::int64_t j = 0; j < m * volume; ++j) {
    partner[j] = reach[j] < 0 ? -1 : out_table.find(static_cast<std::uint64_t>(reach[j]));
  }
  result.rules = compact(partner, m, volume, /*row_is_output=*/false, threads);
  return result;
}

}  // namespace rote
