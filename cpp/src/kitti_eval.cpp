#include "rote/kitti_eval.hpp"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <limits>
#include <numeric>

#include "rote/boxes.hpp"

namespace rote::eval {

Layout make_layout(const std::int64_t* gt_counts, const std::int64_t* dt_counts, std::int64_t num_scans) {
  Layout l;
  l.gt.assign(num_scans + 1, 0);
  l.dt.assign(num_scans + 1, 0);
  l.pair.assign(num_scans + 1, 0);
  for (std::int64_t s = 0; s < num_scans; ++s) {
    if (gt_counts[s] < 0 || dt_counts[s] < 0) throw InvalidArgument("box counts per scan must be non-negative");
    l.gt[s + 1] = l.gt[s] + gt_counts[s];
    l.dt[s + 1] = l.dt[s] + dt_counts[s];
    l.pair[s + 1] = l.pair[s] + gt_counts[s] * dt_counts[s];
  }
  return l;
}

namespace {

// Camera box -> the centre-based LiDAR-style layout box_iou expects: BEV
// rectangle (x, z, l, w) rotated by -rotation_y (a camera box's length axis
// is (cos ry, -sin ry) in the x-z plane), vertical centre y - h/2.
void camera_to_centre(const double* c, double* out) {
  out[0] = c[0];
  out[1] = c[2];
  out[2] = c[1] - 0.5 * c[4];
  out[3] = c[3];
  out[4] = c[5];
  out[5] = c[4];
  out[6] = -c[6];
}

}  // namespace

void camera_box_overlaps(const Layout& layout, const double* gt, const double* dt, double* bev, double* iou3d,
                         int num_threads) {
  const std::int64_t S = layout.num_scans();
#pragma omp parallel for schedule(dynamic, 8) num_threads(threads_for(10.0 * layout.pair[S], num_threads))
  for (std::int64_t s = 0; s < S; ++s) {
    const std::int64_t g0 = layout.gt[s], ng = layout.gt[s + 1] - g0;
    const std::int64_t d0 = layout.dt[s], nd = layout.dt[s + 1] - d0;
    std::vector<double> g(7 * ng);
    for (std::int64_t i = 0; i < ng; ++i) camera_to_centre(gt + 7 * (g0 + i), &g[7 * i]);
    double d[7];
    for (std::int64_t j = 0; j < nd; ++j) {
      camera_to_centre(dt + 7 * (d0 + j), d);
      const Rect rd = bev_rect(d);
      const double vol_d = d[3] * d[4] * d[5];
      for (std::int64_t i = 0; i < ng; ++i) {
        const double* b = &g[7 * i];
        const std::int64_t k = layout.pair[s] + j * ng + i;
        const double inter = rect_intersection_area(rd, bev_rect(b));
        if (bev) {
          const double uni = d[3] * d[4] + b[3] * b[4] - inter;
          bev[k] = (inter > 0.0 && uni > 0.0) ? std::clamp(inter / uni, 0.0, 1.0) : 0.0;
        }
        if (iou3d) {
          double v = 0.0;
          if (inter > 0.0) {
            const double dz = 0.5 * (d[2] - b[2]);
            const double h = std::min(dz + 0.5 * d[5], -dz + 0.5 * b[5]) - std::max(dz - 0.5 * d[5], -dz - 0.5 * b[5]);
            if (h > 0.0) {
              const double iv = inter * h;
              const double uni = vol_d + b[3] * b[4] * b[5] - iv;
              if (uni > 0.0) v = std::clamp(iv / uni, 0.0, 1.0);
            }
          }
          iou3d[k] = v;
        }
      }
    }
  }
}

void image_box_overlaps(const Layout& layout, const double* gt, const double* dt, double* iou, double* over_dt,
                        int num_threads) {
  const std::int64_t S = layout.num_scans();
#pragma omp parallel for schedule(dynamic, 8) num_threads(threads_for(1.25 * layout.pair[S], num_threads))
  for (std::int64_t s = 0; s < S; ++s) {
    const std::int64_t g0 = layout.gt[s], ng = layout.gt[s + 1] - g0;
    const std::int64_t d0 = layout.dt[s], nd = layout.dt[s + 1] - d0;
    for (std::int64_t j = 0; j < nd; ++j) {
      const double* d = dt + 4 * (d0 + j);
      const double area_d = (d[2] - d[0]) * (d[3] - d[1]);
      for (std::int64_t i = 0; i < ng; ++i) {
        const double* g = gt + 4 * (g0 + i);
        const std::int64_t k = layout.pair[s] + j * ng + i;
        double v_iou = 0.0, v_over = 0.0;
        const double iw = std::min(d[2], g[2]) - std::max(d[0], g[0]);
        if (iw > 0.0) {
          const double ih = std::min(d[3], g[3]) - std::max(d[1], g[1]);
          if (ih > 0.0) {
            const double inter = iw * ih;
            const double uni = area_d + (g[2] - g[0]) * (g[3] - g[1]) - inter;
            if (uni > 0.0) v_iou = inter / uni;
            if (area_d > 0.0) v_over = inter / area_d;
          }
        }
        if (iou) iou[k] = v_iou;
        if (over_dt) over_dt[k] = v_over;
      }
    }
  }
}

std::vector<double> select_thresholds(std::vector<double> scores, std::int64_t num_valid_gt, int num_sample_pts) {
  std::sort(scores.begin(), scores.end(), std::greater<double>());
  std::vector<double> kept;
  if (num_valid_gt <= 0) return kept;
  const std::int64_t n = static_cast<std::int64_t>(scores.size());
  const double step = 1.0 / (num_sample_pts - 1.0);
  const double N = static_cast<double>(num_valid_gt);
  double current = 0.0;
  for (std::int64_t i = 0; i < n; ++i) {
    const double l_recall = double(i + 1) / N;
    const double r_recall = i < n - 1 ? double(i + 2) / N : l_recall;
    // Skip a score if the next one lands closer to the recall target.
    if ((r_recall - current) < (current - l_recall) && i < n - 1) continue;
    kept.push_back(scores[i]);
    current += step;
  }
  return kept;
}

namespace {

// One scan's considered boxes and, per considered ground truth, its
// candidate detections (considered, overlap > min_overlap), ascending.
struct ScanCandidates {
  std::vector<std::int64_t> gts;       // considered ground truths, in order
  std::vector<std::int64_t> cand_off;  // gts.size() + 1
  std::vector<std::int64_t> cand_det;
  std::vector<double> cand_ov;
  std::vector<std::int64_t> valid_dets;  // status 0 detections, in order
  std::vector<std::int64_t> dontcares;   // DontCare columns
};

void gather(const CurveInput& in, std::int64_t s, ScanCandidates& c) {
  const Layout& L = *in.layout;
  const std::int64_t g0 = L.gt[s], ng = L.gt[s + 1] - g0;
  const std::int64_t d0 = L.dt[s], nd = L.dt[s + 1] - d0;
  const double* ov = in.overlaps + L.pair[s];
  c.gts.clear();
  c.cand_off.assign(1, 0);
  c.cand_det.clear();
  c.cand_ov.clear();
  c.valid_dets.clear();
  c.dontcares.clear();
  for (std::int64_t i = 0; i < ng; ++i) {
    if (in.gt_is_dontcare && in.gt_is_dontcare[g0 + i]) c.dontcares.push_back(i);
    if (in.gt_status[g0 + i] == kNotConsidered) continue;
    c.gts.push_back(i);
    for (std::int64_t j = 0; j < nd; ++j) {
      if (in.dt_status[d0 + j] == kNotConsidered) continue;
      const double o = ov[j * ng + i];
      if (o > in.min_overlap) {
        c.cand_det.push_back(j);
        c.cand_ov.push_back(o);
      }
    }
    c.cand_off.push_back(static_cast<std::int64_t>(c.cand_det.size()));
  }
  for (std::int64_t j = 0; j < nd; ++j)
    if (in.dt_status[d0 + j] == kValid) c.valid_dets.push_back(j);
}

struct Counts {
  std::vector<std::int64_t> tp, fp, fn;
  std::vector<double> sim;
  explicit Counts(std::size_t t) : tp(t, 0), fp(t, 0), fn(t, 0), sim(t, 0.0) {}
};

}  // namespace

Curve compute_curve(const CurveInput& in, int num_threads) {
  const Layout& L = *in.layout;
  const std::int64_t S = L.num_scans();
  const int threads = threads_for(10.0 * (L.gt[S] + L.dt[S]), num_threads);
  if (in.num_sample_pts < 2) throw InvalidArgument("num_sample_pts must be at least 2");
  Curve curve;
  for (std::int64_t k = 0; k < L.gt[S]; ++k) curve.num_valid_gt += in.gt_status[k] == kValid;

  // Pass 1: with every detection present, each ground truth (in order)
  // takes the highest-scoring unassigned candidate; the scores of true
  // positives on valid ground truth become threshold candidates.
  std::vector<std::vector<double>> tp_scores(threads);
#pragma omp parallel num_threads(threads)
  {
    ScanCandidates c;
    std::vector<char> assigned;
    auto& mine = tp_scores[omp_get_thread_num()];
#pragma omp for schedule(dynamic, 16)
    for (std::int64_t s = 0; s < S; ++s) {
      gather(in, s, c);
      const std::int64_t g0 = L.gt[s], d0 = L.dt[s];
      assigned.assign(L.dt[s + 1] - d0, 0);
      for (std::size_t a = 0; a < c.gts.size(); ++a) {
        std::int64_t best = -1;
        double best_score = -std::numeric_limits<double>::infinity();
        for (std::int64_t t = c.cand_off[a]; t < c.cand_off[a + 1]; ++t) {
          const std::int64_t j = c.cand_det[t];
          if (assigned[j]) continue;
          if (best < 0 || in.dt_score[d0 + j] > best_score) {
            best = j;
            best_score = in.dt_score[d0 + j];
          }
        }
        if (best < 0) continue;
        assigned[best] = 1;
        if (in.gt_status[g0 + c.gts[a]] == kValid && in.dt_status[d0 + best] == kValid) mine.push_back(best_score);
      }
    }
  }
  std::vector<double> all;
  for (const auto& v : tp_scores) all.insert(all.end(), v.begin(), v.end());
  curve.thresholds = select_thresholds(std::move(all), curve.num_valid_gt, in.num_sample_pts);
  const std::size_t T = curve.thresholds.size();

  // Pass 2: at each threshold, each ground truth prefers the valid
  // candidate of largest overlap, else the first ignored one.
  std::vector<Counts> per_thread(threads, Counts(T));
  const bool aos = in.gt_alpha && in.dt_alpha;
  const bool dontcare = in.dontcare_overlaps && in.gt_is_dontcare;
#pragma omp parallel num_threads(threads)
  {
    ScanCandidates c;
    std::vector<char> assigned;
    Counts& acc = per_thread[omp_get_thread_num()];
#pragma omp for schedule(dynamic, 16)
    for (std::int64_t s = 0; s < S; ++s) {
      gather(in, s, c);
      const std::int64_t g0 = L.gt[s], ng = L.gt[s + 1] - g0, d0 = L.dt[s], nd = L.dt[s + 1] - d0;
      const double* score = in.dt_score + d0;
      for (std::size_t k = 0; k < T; ++k) {
        const double thr = curve.thresholds[k];
        assigned.assign(nd, 0);
        for (std::size_t a = 0; a < c.gts.size(); ++a) {
          std::int64_t pick = -1;
          bool pick_ignored = false;
          double max_ov = 0.0;
          for (std::int64_t t = c.cand_off[a]; t < c.cand_off[a + 1]; ++t) {
            const std::int64_t j = c.cand_det[t];
            if (assigned[j] || score[j] < thr) continue;
            if (in.dt_status[d0 + j] == kValid) {
              if (c.cand_ov[t] > max_ov || pick_ignored) {
                pick = j;
                max_ov = c.cand_ov[t];
                pick_ignored = false;
              }
            } else if (pick < 0) {
              pick = j;
              pick_ignored = true;
            }
          }
          const std::int64_t gi = g0 + c.gts[a];
          if (pick < 0) {
            if (in.gt_status[gi] == kValid) ++acc.fn[k];
          } else if (in.gt_status[gi] == kIgnored || pick_ignored) {
            assigned[pick] = 1;
          } else {
            ++acc.tp[k];
            if (aos) acc.sim[k] += (1.0 + std::cos(in.gt_alpha[gi] - in.dt_alpha[d0 + pick])) / 2.0;
            assigned[pick] = 1;
          }
        }
        for (std::int64_t j : c.valid_dets) {
          if (assigned[j] || score[j] < thr) continue;
          bool covered = false;
          if (dontcare) {
            const double* ov = in.dontcare_overlaps + L.pair[s] + j * ng;
            for (std::int64_t i : c.dontcares) {
              if (ov[i] > in.min_overlap) {
                covered = true;
                break;
              }
            }
          }
          if (!covered) ++acc.fp[k];
        }
      }
    }
  }
  curve.tp.assign(T, 0);
  curve.fp.assign(T, 0);
  curve.fn.assign(T, 0);
  curve.similarity.assign(T, 0.0);
  for (const Counts& acc : per_thread) {
    for (std::size_t k = 0; k < T; ++k) {
      curve.tp[k] += acc.tp[k];
      curve.fp[k] += acc.fp[k];
      curve.fn[k] += acc.fn[k];
      curve.similarity[k] += acc.sim[k];
    }
  }
  return curve;
}

std::vector<std::uint8_t> distance_match(const Layout& layout, const double* gt_xy, const double* dt_xy,
                                         const double* dt_score, double threshold, int num_threads) {
  const std::int64_t S = layout.num_scans();
  std::vector<std::uint8_t> matched(layout.dt[S], 0);
#pragma omp parallel num_threads(threads_for(10.0 * layout.pair[S], num_threads))
  {
    std::vector<std::int64_t> order;
    std::vector<char> taken;
#pragma omp for schedule(dynamic, 16)
    for (std::int64_t s = 0; s < S; ++s) {
      const std::int64_t g0 = layout.gt[s], ng = layout.gt[s + 1] - g0;
      const std::int64_t d0 = layout.dt[s], nd = layout.dt[s + 1] - d0;
      order.resize(nd);
      std::iota(order.begin(), order.end(), d0);
      std::sort(order.begin(), order.end(), [&](std::int64_t a, std::int64_t b) {
        return dt_score[a] > dt_score[b] || (dt_score[a] == dt_score[b] && a > b);
      });
      taken.assign(ng, 0);
      for (std::int64_t j : order) {
        std::int64_t best = -1;
        double best_d = std::numeric_limits<double>::infinity();
        for (std::int64_t i = 0; i < ng; ++i) {
          if (taken[i]) continue;
          const double dx = gt_xy[2 * (g0 + i)] - dt_xy[2 * j];
          const double dy = gt_xy[2 * (g0 + i) + 1] - dt_xy[2 * j + 1];
          const double d = std::sqrt(dx * dx + dy * dy);
          if (d < best_d) {
            best_d = d;
            best = i;
          }
        }
        if (best >= 0 && best_d < threshold) {
          taken[best] = 1;
          matched[j] = 1;
        }
      }
    }
  }
  return matched;
}

}  // namespace rote::eval
