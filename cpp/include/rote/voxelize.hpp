// Points to voxels for voxel-based detectors (mean VFE, sparse backbones).
//
// A point p falls in voxel (ix, iy, iz) = floor((p - lo) / size) (computed in
// double precision) if 0 <= i < n on every axis, where the grid has
// n = round((hi - lo) / size) voxels per axis (OpenPCDet's grid size). Points
// outside are dropped. Voxels are numbered in the order in which their first
// point appears; a point whose voxel is new once `max_voxels` voxels exist is
// dropped, as is a point arriving when its voxel already holds `max_points`.
// The result is deterministic: it depends only on the points and their order.
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "rote/common.hpp"

namespace rote {

struct VoxelGridSpec {
  std::array<double, 3> voxel_size{0.0, 0.0, 0.0};  // x, y, z
  std::array<double, 6> range{0, 0, 0, 0, 0, 0};    // x0, y0, z0, x1, y1, z1
};

// Voxels per axis (nx, ny, nz). Throws InvalidArgument on non-positive or
// non-finite sizes, an empty range or more than 2^20 voxels along an axis.
std::array<std::int64_t, 3> voxel_grid_shape(const VoxelGridSpec& spec);

struct Voxels {
  std::int64_t num_voxels = 0;
  std::int64_t max_points = 0;
  std::int64_t channels = 0;
  std::vector<float> features;           // (num_voxels, max_points, channels), zero-padded
  std::vector<std::int32_t> coords;      // (num_voxels, 3): z, y, x
  std::vector<std::int32_t> num_points;  // (num_voxels,)
};

// Every column of `points` (x, y, z and extras such as intensity) is copied
// into the voxel features. Throws InvalidArgument on non-finite coordinates,
// max_points < 1 or max_voxels outside [1, 2^31 - 1].
Voxels voxelize(const PointView& points, const VoxelGridSpec& spec, std::int64_t max_points, std::int64_t max_voxels,
                int num_threads = 0);

// Mean of the first num_points[v] rows of each voxel, (m, channels); zeros for
// a voxel without points. Sums in double precision. Throws InvalidArgument if
// a count is outside [0, max_points].
std::vector<float> mean_voxel_features(const float* features, const std::int32_t* num_points, std::int64_t m,
                                       std::int64_t max_points, std::int64_t channels, int num_threads = 0);

}  // namespace rote
