// Index operations of point-based detectors (PointNet++ / PointRCNN):
// furthest point sampling, ball query, three nearest neighbours and RoI
// point pooling. They only compute indices (and distances); gathering
// features and everything differentiable happens in the caller (torch).
//
// Batched clouds are contiguous (batch, n, 3) float32 arrays. Distances are
// computed in double precision from the float32 coordinates (as everywhere
// in rote), so results are exactly reproducible by a float64 reference.
// Every function validates its sizes and coordinates (finite) and throws
// InvalidArgument. Problems of well under a millisecond run on the calling
// thread: on a busy machine a parallel region can cost more than they do.
#pragma once

#include <cstdint>

#include "rote/common.hpp"

namespace rote {

// Furthest point sampling of each of `batch` clouds of n points: start at
// index 0, then repeatedly take the point whose squared distance to the
// chosen set is largest (ties: lowest index). Chosen points have distance 0,
// so once every distinct location is chosen, duplicates of a chosen point
// (and index 0 itself) can be taken again. out: (batch, npoint).
// O(n * npoint) per cloud with a running minimum-distance array; parallel
// over the clouds, and over the points of each step when there are fewer
// clouds than threads and n is large.
void furthest_point_sample(const float* xyz, std::int64_t batch, std::int64_t n, std::int64_t npoint, std::int64_t* out,
                           int num_threads);

// Ball query: for each of the m queries of each cloud, the first nsample
// point indices in index order with |p - q|^2 < radius^2 (strict), padded
// by repeating the first index found. Rows without any neighbour are all 0
// and found = 0. idx: (batch, m, nsample); found: (batch, m).
void ball_query(const float* xyz, std::int64_t batch, std::int64_t n, const float* new_xyz, std::int64_t m,
                double radius, std::int64_t nsample, std::int64_t* idx, std::uint8_t* found, int num_threads);

// The three nearest known points of each unknown point, nearest first (ties:
// lower index), with their Euclidean distances. If m < 3 the last valid
// neighbour is repeated. unknown: (batch, n, 3), known: (batch, m, 3), m >= 1;
// dist, idx: (batch, n, 3).
void three_nn(const float* unknown, std::int64_t batch, std::int64_t n, const float* known, std::int64_t m, float* dist,
              std::int64_t* idx, int num_threads);

// RoI point pooling indices. For each of the k LiDAR boxes (x, y, z, dx,
// dy, dz, heading; z the centre) of each cloud, the points inside the box
// enlarged by `enlarge` on every side (sizes + 2 * enlarge; the point-in-box
// test of boxes.hpp), sampled to num_sampled indices:
//  * count >= num_sampled: the first num_sampled in index order, or, if
//    `random` is set, a uniformly random subset (in index order) drawn from
//    a generator seeded by (seed, cloud, box), so results do not depend on
//    the number of threads;
//  * 0 < count < num_sampled: the points repeated cyclically;
//  * count == 0: zeros and empty = 1.
// points: (batch, n, 3); boxes: (batch, k, 7) doubles; idx: (batch, k,
// num_sampled); empty: (batch, k).
void roi_pool_indices(const float* points, std::int64_t batch, std::int64_t n, const double* boxes, std::int64_t k,
                      std::int64_t num_sampled, double enlarge, bool random, std::uint64_t seed, std::int64_t* idx,
                      std::uint8_t* empty, int num_threads);

}  // namespace rote
