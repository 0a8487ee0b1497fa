#include "rote/boxes.hpp"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <numeric>

#include "rote/kdtree.hpp"

namespace rote {

namespace {

struct Vec2 {
  double x, y;
};

// One side of a rectangle as a half-plane: points v with
// offset - (nx, ny) . v >= 0 are inside.
struct HalfPlane {
  double nx, ny, offset;
  double value(const Vec2& v) const { return offset - (nx * v.x + ny * v.y); }
};

// Clips the convex polygon `in` (n vertices) by a half-plane into `out`.
// Vertices exactly on the line count as inside; an intersection point is
// only computed between vertices strictly on opposite sides, so touching
// and collinear edges add no spurious vertices and no division by ~0.
int clip(const Vec2* in, int n, const HalfPlane& hp, Vec2* out) {
  int m = 0;
  if (n == 0) return 0;
  Vec2 prev = in[n - 1];
  double fprev = hp.value(prev);
  for (int i = 0; i < n; ++i) {
    const Vec2 cur = in[i];
    const double fcur = hp.value(cur);
    if (fcur >= 0.0) {
      if (fprev < 0.0 && fcur > 0.0) {
        const double t = fprev / (fprev - fcur);
        out[m++] = Vec2{prev.x + t * (cur.x - prev.x), prev.y + t * (cur.y - prev.y)};
      }
      out[m++] = cur;
    } else if (fprev > 0.0) {
      const double t = fprev / (fprev - fcur);
      out[m++] = Vec2{prev.x + t * (cur.x - prev.x), prev.y + t * (cur.y - prev.y)};
    }
    prev = cur;
    fprev = fcur;
  }
  return m;
}

double polygon_area(const Vec2* p, int n) {
  double twice = 0.0;
  for (int i = 0; i < n; ++i) {
    const Vec2& a = p[i];
    const Vec2& b = p[(i + 1) % n];
    twice += a.x * b.y - a.y * b.x;
  }
  return 0.5 * twice;
}

bool degenerate(const Rect& r) { return !(r.w > 0.0) || !(r.h > 0.0); }

}  // namespace

double rect_intersection_area(const Rect& a, const Rect& b) {
  if (degenerate(a) || degenerate(b)) return 0.0;
  // Recentre on the mutual centre: a sits at +d, b at -d.
  const double dx = 0.5 * (a.cx - b.cx), dy = 0.5 * (a.cy - b.cy);
  // Quick reject: the circumscribed circles do not meet (with a margin so
  // that rounding can never reject a pair that touches).
  const double ra = 0.5 * std::hypot(a.w, a.h), rb = 0.5 * std::hypot(b.w, b.h);
  const double reach = (ra + rb) * (1.0 + 1e-12);
  if (4.0 * (dx * dx + dy * dy) > reach * reach) return 0.0;

  const double ca = std::cos(a.theta), sa = std::sin(a.theta);
  const double cb = std::cos(b.theta), sb = std::sin(b.theta);
  // Corners of a, counter-clockwise.
  Vec2 buf0[16], buf1[16];
  const double hw = 0.5 * a.w, hh = 0.5 * a.h;
  const double lx[4] = {-hw, hw, hw, -hw};
  const double ly[4] = {-hh, -hh, hh, hh};
  for (int k = 0; k < 4; ++k) {
    buf0[k] = Vec2{dx + ca * lx[k] - sa * ly[k], dy + sa * lx[k] + ca * ly[k]};
  }
  // b's four sides as half-planes around its centre (-dx, -dy): along its
  // axes u = (cb, sb) and v = (-sb, cb), |u . (p - c)| <= w/2, |v . (p - c)| <= h/2.
  const double uc = cb * -dx + sb * -dy;
  const double vc = -sb * -dx + cb * -dy;
  const HalfPlane planes[4] = {
      {cb, sb, uc + 0.5 * b.w},
      {-cb, -sb, -uc + 0.5 * b.w},
      {-sb, cb, vc + 0.5 * b.h},
      {sb, -cb, -vc + 0.5 * b.h},
  };
  int n = 4;
  Vec2* in = buf0;
  Vec2* out = buf1;
  for (const HalfPlane& hp : planes) {
    n = clip(in, n, hp, out);
    std::swap(in, out);
    if (n < 3) return 0.0;
  }
  const double area = polygon_area(in, n);
  // Rounding can only push the result a hair outside [0, min area].
  return std::clamp(area, 0.0, std::min(a.w * a.h, b.w * b.h));
}

double rect_iou(const Rect& a, const Rect& b) {
  const double inter = rect_intersection_area(a, b);
  if (inter <= 0.0) return 0.0;
  const double uni = a.w * a.h + b.w * b.h - inter;
  if (!(uni > 0.0)) return 0.0;
  return std::clamp(inter / uni, 0.0, 1.0);
}

double box_iou(const double* a, const double* b, bool three_d) {
  const Rect ra = bev_rect(a), rb = bev_rect(b);
  if (!three_d) return rect_iou(ra, rb);
  if (!(a[5] > 0.0) || !(b[5] > 0.0)) return 0.0;
  const double inter = rect_intersection_area(ra, rb);
  if (inter <= 0.0) return 0.0;
  // Vertical overlap, recentred on the pair's mid height.
  const double dz = 0.5 * (a[2] - b[2]);
  const double top = std::min(dz + 0.5 * a[5], -dz + 0.5 * b[5]);
  const double bottom = std::max(dz - 0.5 * a[5], -dz - 0.5 * b[5]);
  const double height = top - bottom;
  if (height <= 0.0) return 0.0;
  const double inter_vol = inter * height;
  const double uni = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter_vol;
  if (!(uni > 0.0)) return 0.0;
  return std::clamp(inter_vol / uni, 0.0, 1.0);
}

void check_boxes(const double* boxes, std::int64_t n, int cols, int first_extent, int num_extents,
                 const std::string& what) {
  for (std::int64_t i = 0; i < n; ++i) {
    const double* r = boxes + i * cols;
    for (int k = 0; k < cols; ++k) {
      if (!std::isfinite(r[k])) {
        throw InvalidArgument(what + " contains non-finite values (NaN or inf), e.g. at row " + std::to_string(i));
      }
    }
    for (int k = first_extent; k < first_extent + num_extents; ++k) {
      if (r[k] < 0.0) {
        throw InvalidArgument(what + " has a negative size, e.g. at row " + std::to_string(i));
      }
    }
  }
}

void rect_iou_matrix(const double* a, std::int64_t na, const double* b, std::int64_t nb, double* out, int num_threads) {
#pragma omp parallel for schedule(dynamic, 16) num_threads(threads_for(20.0 * na * nb, num_threads))
  for (std::int64_t i = 0; i < na; ++i) {
    const double* p = a + 5 * i;
    const Rect ra{p[0], p[1], p[2], p[3], p[4]};
    for (std::int64_t j = 0; j < nb; ++j) {
      const double* q = b + 5 * j;
      out[i * nb + j] = rect_iou(ra, Rect{q[0], q[1], q[2], q[3], q[4]});
    }
  }
}

void box_iou_matrix(const double* a, std::int64_t na, const double* b, std::int64_t nb, bool three_d, double* out,
                    int num_threads) {
#pragma omp parallel for schedule(dynamic, 16) num_threads(threads_for(20.0 * na * nb, num_threads))
  for (std::int64_t i = 0; i < na; ++i) {
    for (std::int64_t j = 0; j < nb; ++j) out[i * nb + j] = box_iou(a + 7 * i, b + 7 * j, three_d);
  }
}

namespace {

// A box prepared for point tests, with its (slightly padded) BEV bounds.
struct PreparedBox {
  double cx, cy, cz, hx, hy, hz, c, s;
  double xmin, xmax, ymin, ymax;
};

PreparedBox prepare(const double* b) {
  PreparedBox p;
  p.cx = b[0];
  p.cy = b[1];
  p.cz = b[2];
  p.hx = 0.5 * b[3];
  p.hy = 0.5 * b[4];
  p.hz = 0.5 * b[5];
  p.c = std::cos(b[6]);
  p.s = std::sin(b[6]);
  const double ex = std::abs(p.c) * p.hx + std::abs(p.s) * p.hy;
  const double ey = std::abs(p.s) * p.hx + std::abs(p.c) * p.hy;
  // The padding only widens the candidate test; the exact test decides.
  const double pad = 1e-9 * (1.0 + std::abs(p.cx) + std::abs(p.cy) + ex + ey);
  p.xmin = p.cx - ex - pad;
  p.xmax = p.cx + ex + pad;
  p.ymin = p.cy - ey - pad;
  p.ymax = p.cy + ey + pad;
  return p;
}

bool contains(const PreparedBox& b, const float* q) {
  const double px = q[0], py = q[1], pz = q[2];
  if (!(std::abs(pz - b.cz) <= b.hz)) return false;
  const double dx = px - b.cx, dy = py - b.cy;
  const double lx = dx * b.c + dy * b.s;
  const double ly = -dx * b.s + dy * b.c;
  return std::abs(lx) < b.hx && std::abs(ly) < b.hy;
}

// A uniform BEV grid over the boxes' bounds; each cell lists, in ascending
// order, the boxes whose bounds overlap it.
class BoxGrid {
 public:
  BoxGrid(const std::vector<PreparedBox>& boxes) : boxes_(boxes) {
    const std::int64_t n = static_cast<std::int64_t>(boxes.size());
    if (n == 0) return;
    x0_ = boxes[0].xmin, y0_ = boxes[0].ymin;
    double x1 = boxes[0].xmax, y1 = boxes[0].ymax;
    std::vector<double> extents;
    extents.reserve(n);
    for (const PreparedBox& b : boxes) {
      x0_ = std::min(x0_, b.xmin);
      y0_ = std::min(y0_, b.ymin);
      x1 = std::max(x1, b.xmax);
      y1 = std::max(y1, b.ymax);
      extents.push_back(std::max(b.xmax - b.xmin, b.ymax - b.ymin));
    }
    // Cell edge: the median box extent, grown until there are at most
    // ~4 cells per box (and never more than 2^22 cells).
    std::nth_element(extents.begin(), extents.begin() + n / 2, extents.end());
    const double span_x = x1 - x0_, span_y = y1 - y0_;
    cell_ = std::max({extents[n / 2], 1e-6 * std::max(span_x, span_y), 1e-9});
    const double max_cells = std::min(4.0 * double(n) + 16.0, 4194304.0);
    while ((std::floor(span_x / cell_) + 1.0) * (std::floor(span_y / cell_) + 1.0) > max_cells) cell_ *= 1.5;
    nx_ = static_cast<std::int64_t>(std::floor(span_x / cell_)) + 1;
    ny_ = static_cast<std::int64_t>(std::floor(span_y / cell_)) + 1;
    std::vector<std::int64_t> counts(nx_ * ny_ + 1, 0);
    for (int pass = 0; pass < 2; ++pass) {
      for (std::int64_t k = 0; k < n; ++k) {
        const PreparedBox& b = boxes[k];
        const std::int64_t ix0 = clamp_x(b.xmin), ix1 = clamp_x(b.xmax);
        const std::int64_t iy0 = clamp_y(b.ymin), iy1 = clamp_y(b.ymax);
        for (std::int64_t ix = ix0; ix <= ix1; ++ix) {
          for (std::int64_t iy = iy0; iy <= iy1; ++iy) {
            const std::int64_t cell = ix * ny_ + iy;
            if (pass == 0) {
              ++counts[cell + 1];
            } else {
              items_[cursor_[cell]++] = static_cast<std::int32_t>(k);
            }
          }
        }
      }
      if (pass == 0) {
        std::partial_sum(counts.begin(), counts.end(), counts.begin());
        offsets_ = counts;
        cursor_.assign(counts.begin(), counts.end() - 1);
        items_.resize(counts.back());
      }
    }
  }

  // Calls f(k) for every box k containing q, in ascending k, until f returns false.
  template <typename F>
  void for_each_containing(const float* q, F&& f) const {
    if (nx_ == 0) return;
    const double px = q[0], py = q[1];
    const double fx = std::floor((px - x0_) / cell_), fy = std::floor((py - y0_) / cell_);
    if (!(fx >= 0.0 && fy >= 0.0 && fx < double(nx_) && fy < double(ny_))) return;
    const std::int64_t cell = static_cast<std::int64_t>(fx) * ny_ + static_cast<std::int64_t>(fy);
    for (std::int64_t t = offsets_[cell]; t < offsets_[cell + 1]; ++t) {
      const PreparedBox& b = boxes_[items_[t]];
      if (px < b.xmin || px > b.xmax || py < b.ymin || py > b.ymax) continue;
      if (contains(b, q) && !f(items_[t])) return;
    }
  }

 private:
  std::int64_t clamp_x(double x) const {
    return std::clamp<std::int64_t>(static_cast<std::int64_t>(std::floor((x - x0_) / cell_)), 0, nx_ - 1);
  }
  std::int64_t clamp_y(double y) const {
    return std::clamp<std::int64_t>(static_cast<std::int64_t>(std::floor((y - y0_) / cell_)), 0, ny_ - 1);
  }

  const std::vector<PreparedBox>& boxes_;
  double x0_ = 0.0, y0_ = 0.0, cell_ = 1.0;
  std::int64_t nx_ = 0, ny_ = 0;
  std::vector<std::int64_t> offsets_, cursor_;
  std::vector<std::int32_t> items_;
};

std::vector<PreparedBox> prepare_all(const double* boxes, std::int64_t n) {
  std::vector<PreparedBox> out;
  out.reserve(n);
  for (std::int64_t k = 0; k < n; ++k) out.push_back(prepare(boxes + 7 * k));
  return out;
}

}  // namespace

std::vector<std::int32_t> points_in_boxes(const PointView& points, const double* boxes, std::int64_t num_boxes,
                                          int num_threads) {
  if (num_boxes > std::int64_t(INT32_MAX)) throw InvalidArgument("too many boxes (more than 2^31 - 1)");
  const std::vector<PreparedBox> prepared = prepare_all(boxes, num_boxes);
  const BoxGrid grid(prepared);
  std::vector<std::int32_t> out(points.n, -1);
#pragma omp parallel for schedule(static, 4096) num_threads(threads_for(0.2 * points.n, num_threads))
  for (std::int64_t i = 0; i < points.n; ++i) {
    grid.for_each_containing(points[i], [&](std::int32_t k) {
      out[i] = k;
      return false;
    });
  }
  return out;
}

NeighborLists box_point_indices(const PointView& points, const double* boxes, std::int64_t num_boxes, int num_threads) {
  if (num_boxes > std::int64_t(INT32_MAX)) throw InvalidArgument("too many boxes (more than 2^31 - 1)");
  const std::vector<PreparedBox> prepared = prepare_all(boxes, num_boxes);
  const BoxGrid grid(prepared);
  const int threads = threads_for(0.2 * points.n, num_threads);
  // Per thread, (box, point) hits of a contiguous range of points; merged
  // by a counting sort on the box, which keeps point indices ascending.
  std::vector<std::vector<std::pair<std::int32_t, std::int64_t>>> hits(threads);
#pragma omp parallel num_threads(threads)
  {
    auto& mine = hits[omp_get_thread_num()];
#pragma omp for schedule(static)
    for (std::int64_t i = 0; i < points.n; ++i) {
      grid.for_each_containing(points[i], [&](std::int32_t k) {
        mine.emplace_back(k, i);
        return true;
      });
    }
  }
  NeighborLists lists;
  lists.offsets.assign(num_boxes + 1, 0);
  for (const auto& h : hits)
    for (const auto& [k, i] : h) ++lists.offsets[k + 1];
  std::partial_sum(lists.offsets.begin(), lists.offsets.end(), lists.offsets.begin());
  lists.indices.resize(lists.offsets.back());
  std::vector<std::int64_t> cursor(lists.offsets.begin(), lists.offsets.end() - 1);
  // Static scheduling hands thread t the t-th contiguous block of points,
  // so visiting the threads in order visits the points in order.
  for (const auto& h : hits)
    for (const auto& [k, i] : h) lists.indices[cursor[k]++] = i;
  return lists;
}

std::vector<std::int64_t> nms(const double* boxes, std::int64_t n, const double* scores, double iou_threshold,
                              bool three_d, int num_threads, std::int64_t max_keep) {
  (void)num_threads;  // greedy NMS is sequential; the KD-tree keeps it near O(n log n)
  std::vector<std::int64_t> order(n);
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](std::int64_t i, std::int64_t j) { return scores[i] > scores[j]; });
  std::vector<std::int64_t> rank(n);
  for (std::int64_t a = 0; a < n; ++a) rank[order[a]] = a;
  // Two boxes can only overlap if their BEV centres are closer than the sum
  // of their circumscribed radii: a KD-tree over the centres finds those
  // candidates, so a kept box is compared with its neighbours only.
  std::vector<double> radius(n);
  double max_radius = 0.0;
  std::vector<float> centres(3 * n, 0.0f);
  for (std::int64_t i = 0; i < n; ++i) {
    radius[i] = 0.5 * std::hypot(boxes[7 * i + 3], boxes[7 * i + 4]);
    max_radius = std::max(max_radius, radius[i]);
    // Relative to the first box: float32 keeps centimetres far from the origin.
    centres[3 * i] = static_cast<float>(boxes[7 * i] - boxes[0]);
    centres[3 * i + 1] = static_cast<float>(boxes[7 * i + 1] - boxes[1]);
  }
  std::vector<char> suppressed(n, 0);
  std::vector<std::int64_t> keep;
  if (n == 0 || max_keep == 0) return keep;
  const KDTree tree(PointView{centres.data(), n, 3}, 16, 1);
  for (std::int64_t a = 0; a < n; ++a) {
    const std::int64_t i = order[a];
    if (suppressed[i]) continue;
    keep.push_back(i);
    if (max_keep > 0 && static_cast<std::int64_t>(keep.size()) == max_keep) break;
    const double* bi = boxes + 7 * i;
    // Float32 centres: widen the search radius so rounding cannot drop a pair.
    const double reach = (radius[i] + max_radius) * (1.0 + 1e-6) + 1e-3;
    const NeighborLists near = tree.search_radius(PointView{&centres[3 * i], 1, 3}, &reach, false, 1);
    for (const std::int64_t j : near.indices) {
      if (rank[j] <= a || suppressed[j]) continue;
      const double* bj = boxes + 7 * j;
      const double dx = bi[0] - bj[0], dy = bi[1] - bj[1], r = (radius[i] + radius[j]) * (1.0 + 1e-12);
      if (dx * dx + dy * dy > r * r) continue;
      if (box_iou(bi, bj, three_d) > iou_threshold) suppressed[j] = 1;
    }
  }
  return keep;
}

}  // namespace rote
