#include "rote/voxelize.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "rote/radius_grid.hpp"

namespace rote {

std::array<std::int64_t, 3> voxel_grid_shape(const VoxelGridSpec& spec) {
  static const char* axis[3] = {"x", "y", "z"};
  std::array<std::int64_t, 3> shape{};
  for (int a = 0; a < 3; ++a) {
    const double size = spec.voxel_size[a];
    const double lo = spec.range[a], hi = spec.range[a + 3];
    if (!(std::isfinite(size) && size > 0.0)) {
      throw InvalidArgument(std::string("voxel size along ") + axis[a] + " must be positive and finite");
    }
    if (!(std::isfinite(lo) && std::isfinite(hi) && hi > lo)) {
      throw InvalidArgument(std::string("point range along ") + axis[a] + " must be finite with max > min");
    }
    const double n = std::round((hi - lo) / size);
    if (!(n >= 1.0)) throw InvalidArgument(std::string("point range along ") + axis[a] + " holds no voxel");
    if (n > double(1 << 20)) {
      throw InvalidArgument(std::string("more than 2^20 voxels along ") + axis[a]);
    }
    shape[a] = static_cast<std::int64_t>(n);
  }
  return shape;
}

Voxels voxelize(const PointView& points, const VoxelGridSpec& spec, std::int64_t max_points, std::int64_t max_voxels,
                int num_threads) {
  if (max_points < 1) throw InvalidArgument("max_points_per_voxel must be at least 1");
  if (max_voxels < 1 || max_voxels > std::numeric_limits<std::int32_t>::max()) {
    throw InvalidArgument("max_voxels must be in [1, 2^31 - 1]");
  }
  if (points.stride < 3) throw InvalidArgument("points must have at least 3 columns");
  const auto shape = voxel_grid_shape(spec);
  check_finite(points, "points");
  const std::int64_t n = points.n;
  const std::int64_t c = points.stride;

  // Linear voxel index (z * ny + y) * nx + x of every point, -1 outside.
  std::vector<std::int64_t> cell(static_cast<std::size_t>(n));
  const int threads = threads_for(10.0 * double(n), num_threads);
#pragma omp parallel for schedule(static) num_threads(threads)
  for (std::int64_t i = 0; i < n; ++i) {
    const float* p = points[i];
    std::int64_t idx[3];
    bool inside = true;
    for (int a = 0; a < 3; ++a) {
      const double v = std::floor((double(p[a]) - spec.range[a]) / spec.voxel_size[a]);
      inside = inside && v >= 0.0 && v < double(shape[a]);
      idx[a] = inside ? static_cast<std::int64_t>(v) : 0;
    }
    cell[i] = inside ? (idx[2] * shape[1] + idx[1]) * shape[0] + idx[0] : -1;
  }

  // Serial pass in point order: voxel ids in first-seen order, slots in voxels.
  CellTable table;
  table.reserve(static_cast<std::size_t>(std::min<std::int64_t>(n, max_voxels)));
  std::vector<std::int32_t> voxel_of(static_cast<std::size_t>(n), -1), slot_of(static_cast<std::size_t>(n), 0);
  std::vector<std::int32_t> counts;
  std::vector<std::int64_t> keys;
  for (std::int64_t i = 0; i < n; ++i) {
    if (cell[i] < 0) continue;
    const std::uint64_t key = static_cast<std::uint64_t>(cell[i]);
    std::int32_t id = table.find(key);
    if (id < 0) {
      if (static_cast<std::int64_t>(counts.size()) >= max_voxels) continue;
      id = table.insert(key);
      counts.push_back(0);
      keys.push_back(cell[i]);
    }
    if (counts[id] >= max_points) continue;
    voxel_of[i] = id;
    slot_of[i] = counts[id]++;
  }

  Voxels out;
  out.num_voxels = static_cast<std::int64_t>(counts.size());
  out.max_points = max_points;
  out.channels = c;
  out.features.assign(static_cast<std::size_t>(out.num_voxels * max_points * c), 0.0f);
  out.num_points = std::move(counts);
  out.coords.resize(static_cast<std::size_t>(3 * out.num_voxels));
  for (std::int64_t v = 0; v < out.num_voxels; ++v) {
    const std::int64_t k = keys[v];
    out.coords[3 * v + 0] = static_cast<std::int32_t>(k / (shape[0] * shape[1]));
    out.coords[3 * v + 1] = static_cast<std::int32_t>((k / shape[0]) % shape[1]);
    out.coords[3 * v + 2] = static_cast<std::int32_t>(k % shape[0]);
  }
  float* dst = out.features.data();
#pragma omp parallel for schedule(static) num_threads(threads)
  for (std::int64_t i = 0; i < n; ++i) {
    if (voxel_of[i] < 0) continue;
    std::copy(points[i], points[i] + c, dst + (std::int64_t(voxel_of[i]) * max_points + slot_of[i]) * c);
  }
  return out;
}

std::vector<float> mean_voxel_features(const float* features, const std::int32_t* num_points, std::int64_t m,
                                       std::int64_t max_points, std::int64_t channels, int num_threads) {
  if (m < 0 || max_points < 1 || channels < 1) throw InvalidArgument("mean_voxel_features: bad shape");
  for (std::int64_t v = 0; v < m; ++v) {
    if (num_points[v] < 0 || num_points[v] > max_points) {
      throw InvalidArgument("num_points[" + std::to_string(v) + "] = " + std::to_string(num_points[v]) +
                            " is outside [0, max_points]");
    }
  }
  std::vector<float> mean(static_cast<std::size_t>(m * channels), 0.0f);
  const int threads = threads_for(double(m) * double(max_points * channels), num_threads);
#pragma omp parallel for schedule(static) num_threads(threads)
  for (std::int64_t v = 0; v < m; ++v) {
    const std::int64_t count = num_points[v];
    if (count == 0) continue;
    for (std::int64_t ch = 0; ch < channels; ++ch) {
      double sum = 0.0;
      for (std::int64_t j = 0; j < count; ++j) sum += features[(v * max_points + j) * channels + ch];
      mean[v * channels + ch] = static_cast<float>(sum / double(count));
    }
  }
  return mean;
}

}  // namespace rote
