// Box geometry: rotated-rectangle intersection and IoU, 3D box IoU,
// point-in-box tests and non-maximum suppression.
//
// Conventions (docs/method.md §0):
//  * Rect (cx, cy, w, h, theta): corners c + R(theta) (+-w/2, +-h/2), R the
//    counter-clockwise rotation in a y-up frame.
//  * LiDAR box (x, y, z, dx, dy, dz, heading): z is the box centre, dx runs
//    along the heading, heading counter-clockwise from +x. Its bird's-eye
//    view is the Rect (x, y, dx, dy, heading).
//
// Everything is computed in double precision. Each pair is recentred on its
// mutual centre before clipping, so boxes far from the origin lose nothing;
// the clipping works on the boxes' own half-planes (no intersection of
// nearly parallel lines is ever solved) and IoU is clamped to [0, 1].
// Boxes with a zero (or negative) extent have zero area and IoU 0.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "rote/common.hpp"

namespace rote {

struct Rect {
  double cx, cy, w, h, theta;
};

// Area of the intersection of two rotated rectangles (0 when disjoint or
// either is degenerate).
double rect_intersection_area(const Rect& a, const Rect& b);

// Intersection over union of two rotated rectangles, in [0, 1].
double rect_iou(const Rect& a, const Rect& b);

// Bird's-eye-view rectangle of a LiDAR box given as 7 doubles.
inline Rect bev_rect(const double* box) { return Rect{box[0], box[1], box[3], box[4], box[6]}; }

// IoU of two LiDAR boxes (7 doubles each): BEV when three_d is false, else
// BEV intersection times vertical overlap over the union of volumes.
double box_iou(const double* a, const double* b, bool three_d);

// Throws InvalidArgument naming `what` if any of the n x cols values is not
// finite, or if one of the extent columns [first_extent, first_extent +
// num_extents) is negative.
void check_boxes(const double* boxes, std::int64_t n, int cols, int first_extent, int num_extents,
                 const std::string& what);

// Dense IoU matrices, row-major (na, nb), OpenMP over rows.
// Rects are (n, 5) arrays, LiDAR boxes (n, 7) arrays.
void rect_iou_matrix(const double* a, std::int64_t na, const double* b, std::int64_t nb, double* out, int num_threads);
void box_iou_matrix(const double* a, std::int64_t na, const double* b, std::int64_t nb, bool three_d, double* out,
                    int num_threads);

// For each point, the index of the first box (in box order) containing it,
// -1 for none. A point p is inside box b iff |p.z - b.z| <= dz/2 and, in the
// box's own axes, |lx| < dx/2 and |ly| < dy/2 (docs/method.md §3.1).
std::vector<std::int32_t> points_in_boxes(const PointView& points, const double* boxes, std::int64_t num_boxes,
                                          int num_threads);

// The points of every box, ascending point indices (boxes may share points).
NeighborLists box_point_indices(const PointView& points, const double* boxes, std::int64_t num_boxes, int num_threads);

// Greedy non-maximum suppression: visit boxes by descending score (ties:
// lower index first), keep a box unless its IoU with a kept one exceeds
// iou_threshold. Returns the kept indices, highest score first; with
// max_keep >= 0, stops once that many are kept (the first max_keep of the
// full result, without visiting the rest).
std::vector<std::int64_t> nms(const double* boxes, std::int64_t n, const double* scores, double iou_threshold,
                              bool three_d, int num_threads, std::int64_t max_keep = -1);

}  // namespace rote
