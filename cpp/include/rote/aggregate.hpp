// Multi-traversal aggregation (docs/method.md §1): the frames of one traversal,
// each with its 4x4 sensor-to-world pose, brought into a reference frame and
// concatenated into one dense cloud.
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "rote/common.hpp"

namespace rote {

struct AggregateOptions {
  // Keep points whose horizontal distance from the reference origin is at
  // most this (in the reference frame); <= 0 keeps everything.
  double max_range = 0.0;
  // Remove the ego vehicle's own returns: points with |x| < ego_half[0] and
  // |y| < ego_half[1] in their own sensor frame; zeros disable it.
  std::array<double, 2> ego_half{0.0, 0.0};
  // Replace the points of each cubic voxel of this edge by their centroid
  // (voxels in first-seen order); <= 0 disables it.
  double voxel_size = 0.0;
};

// poses: one row-major 4x4 sensor-to-world matrix (16 doubles) per frame.
// reference_pose: the 4x4 sensor-to-world pose of the reference frame.
// Returns (M, 3) row-major float32 in the reference frame.
std::vector<float> aggregate_traversal(const std::vector<PointView>& frames, const double* poses,
                                       const double* reference_pose, const AggregateOptions& options,
                                       int num_threads = 0);

// Centroid of the points of each voxel of edge `voxel_size`, first-seen order.
std::vector<float> voxel_downsample(const PointView& points, double voxel_size);

// Inverse of a rigid 4x4 transform [R t; 0 1] (row-major). Throws if the
// matrix is not rigid (last row not 0 0 0 1, R not orthonormal, or a reflection).
std::array<double, 16> invert_rigid(const double* m);

}  // namespace rote
