#include "rote/aggregate.hpp"

#include <omp.h>

#include <cmath>
#include <limits>

#include "rote/radius_grid.hpp"

namespace rote {

std::array<double, 16> invert_rigid(const double* m) {
  for (int k = 0; k < 16; ++k) {
    if (!std::isfinite(m[k])) throw InvalidArgument("pose contains non-finite values");
  }
  if (std::abs(m[12]) > 1e-9 || std::abs(m[13]) > 1e-9 || std::abs(m[14]) > 1e-9 || std::abs(m[15] - 1.0) > 1e-9) {
    throw InvalidArgument("pose must be a 4x4 rigid transform with last row [0, 0, 0, 1]");
  }
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) {
      double dot = 0.0;
      for (int k = 0; k < 3; ++k) dot += m[4 * k + i] * m[4 * k + j];
      if (std::abs(dot - (i == j ? 1.0 : 0.0)) > 1e-4) {
        throw InvalidArgument("pose rotation is not orthonormal (R^T R != I)");
      }
    }
  }
  const double det =
      m[0] * (m[5] * m[10] - m[6] * m[9]) - m[1] * (m[4] * m[10] - m[6] * m[8]) + m[2] * (m[4] * m[9] - m[5] * m[8]);
  if (det < 0.0) throw InvalidArgument("pose rotation is a reflection (determinant -1), not a rigid motion");
  std::array<double, 16> inv{};
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) inv[4 * i + j] = m[4 * j + i];  // R^T
    inv[4 * i + 3] = -(m[0 * 4 + i] * m[3] + m[1 * 4 + i] * m[7] + m[2 * 4 + i] * m[11]);
  }
  inv[15] = 1.0;
  return inv;
}

namespace {
std::array<double, 16> multiply(const std::array<double, 16>& a, const double* b) {
  std::array<double, 16> c{};
  for (int i = 0; i < 4; ++i) {
    for (int j = 0; j < 4; ++j) {
      double s = 0.0;
      for (int k = 0; k < 4; ++k) s += a[4 * i + k] * b[4 * k + j];
      c[4 * i + j] = s;
    }
  }
  return c;
}
}  // namespace

std::vector<float> aggregate_traversal(const std::vector<PointView>& frames, const double* poses,
                                       const double* reference_pose, const AggregateOptions& options, int num_threads) {
  const std::array<double, 16> world_to_ref = invert_rigid(reference_pose);
  const std::int64_t F = static_cast<std::int64_t>(frames.size());
  std::vector<std::array<double, 16>> to_ref(F);
  for (std::int64_t f = 0; f < F; ++f) {
    invert_rigid(poses + 16 * f);  // validates the pose
    to_ref[f] = multiply(world_to_ref, poses + 16 * f);
  }
  const bool crop_ego = options.ego_half[0] > 0.0 && options.ego_half[1] > 0.0;
  const bool crop_range = options.max_range > 0.0;
  const double range2 = options.max_range * options.max_range;

  // Two passes over each frame (count, then write) so frames run in parallel
  // and the output keeps frame order.
  auto keep = [&](const float* p, const std::array<double, 16>& m, double out[3]) {
    if (crop_ego && std::abs(p[0]) < options.ego_half[0] && std::abs(p[1]) < options.ego_half[1]) return false;
    for (int i = 0; i < 3; ++i) out[i] = m[4 * i] * p[0] + m[4 * i + 1] * p[1] + m[4 * i + 2] * p[2] + m[4 * i + 3];
    return !(crop_range && out[0] * out[0] + out[1] * out[1] > range2);
  };
  std::vector<std::int64_t> start(F + 1, 0);
  const int threads = resolve_threads(num_threads);
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
  for (std::int64_t f = 0; f < F; ++f) {
    std::int64_t n = 0;
    double out[3];
    for (std::int64_t i = 0; i < frames[f].n; ++i) n += keep(frames[f][i], to_ref[f], out);
    start[f + 1] = n;
  }
  for (std::int64_t f = 0; f < F; ++f) start[f + 1] += start[f];
  std::vector<float> cloud(static_cast<std::size_t>(start[F]) * 3);
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
  for (std::int64_t f = 0; f < F; ++f) {
    float* dst = cloud.data() + 3 * start[f];
    double out[3];
    for (std::int64_t i = 0; i < frames[f].n; ++i) {
      if (!keep(frames[f][i], to_ref[f], out)) continue;
      *dst++ = static_cast<float>(out[0]);
      *dst++ = static_cast<float>(out[1]);
      *dst++ = static_cast<float>(out[2]);
    }
  }
  if (options.voxel_size > 0.0) {
    return voxel_downsample(PointView{cloud.data(), start[F], 3}, options.voxel_size);
  }
  return cloud;
}

std::vector<float> voxel_downsample(const PointView& points, double voxel_size) {
  if (!(voxel_size > 0.0) || !std::isfinite(voxel_size)) {
    throw InvalidArgument("voxel_size must be a positive finite number");
  }
  if (points.n == 0) return {};
  std::array<double, 3> lo, hi;
  GridFrame::bounds({points}, lo, hi);
  const double inv = 1.0 / voxel_size;
  for (int a = 0; a < 3; ++a) {
    if (!((hi[a] - lo[a]) * inv + 2.0 < static_cast<double>(GridFrame::kCellsPerAxis))) {
      throw InvalidArgument("the cloud spans more than 2^21 voxels of size " + std::to_string(voxel_size) +
                            " along one axis");
    }
  }
  CellTable table;
  table.reserve(static_cast<std::size_t>(points.n / 4 + 16));
  std::vector<double> sums;  // x, y, z, count per voxel
  for (std::int64_t i = 0; i < points.n; ++i) {
    const float* p = points[i];
    const std::array<std::int64_t, 3> c{static_cast<std::int64_t>(std::floor((p[0] - lo[0]) * inv)),
                                        static_cast<std::int64_t>(std::floor((p[1] - lo[1]) * inv)),
                                        static_cast<std::int64_t>(std::floor((p[2] - lo[2]) * inv))};
    const std::int32_t id = table.insert(GridFrame::pack(c));
    if (static_cast<std::size_t>(id) * 4 == sums.size()) sums.resize(sums.size() + 4, 0.0);
    double* s = &sums[static_cast<std::size_t>(id) * 4];
    s[0] += p[0];
    s[1] += p[1];
    s[2] += p[2];
    s[3] += 1.0;
  }
  std::vector<float> out(table.size() * 3);
  for (std::size_t v = 0; v < table.size(); ++v) {
    const double* s = &sums[v * 4];
    for (int a = 0; a < 3; ++a) out[3 * v + a] = static_cast<float>(s[a] / s[3]);
  }
  return out;
}

}  // namespace rote
