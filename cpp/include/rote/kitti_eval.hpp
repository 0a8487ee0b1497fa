// Matching and statistics loops of the detection evaluators:
//  * KITTI-metric AP (docs/method.md §6.1): batched per-scan overlap
//    matrices, score-threshold selection and the per-threshold TP/FP/FN
//    counts;
//  * nuScenes-style distance matching (docs/method.md §6.3).
//
// A batch is S scans whose ground truths and detections are concatenated:
// scan s owns ground-truth rows [gt[s], gt[s+1]) and detection rows
// [dt[s], dt[s+1]); its overlap matrix is a row-major (n_dt, n_gt) block
// starting at pair[s] of a flat array (detections are rows).
#pragma once

#include <cstdint>
#include <vector>

#include "rote/common.hpp"

namespace rote::eval {

struct Layout {
  std::vector<std::int64_t> gt, dt, pair;  // S + 1 offsets each
  std::int64_t num_scans() const { return static_cast<std::int64_t>(gt.size()) - 1; }
};

// Throws InvalidArgument on negative counts.
Layout make_layout(const std::int64_t* gt_counts, const std::int64_t* dt_counts, std::int64_t num_scans);

// KITTI camera boxes (n, 7): x y z (bottom centre, y down), l h w, rotation_y.
// BEV IoU on the x-z plane and 3D IoU (vertical extent [y - h, y]); either
// output may be null.
void camera_box_overlaps(const Layout& layout, const double* gt, const double* dt, double* bev, double* iou3d,
                         int num_threads);

// Image boxes (n, 4): x1 y1 x2 y2. IoU, and intersection over the
// detection's own area (for DontCare regions); either output may be null.
void image_box_overlaps(const Layout& layout, const double* gt, const double* dt, double* iou, double* over_dt,
                        int num_threads);

// Status codes of boxes for one (class, difficulty) evaluation.
constexpr std::int8_t kNotConsidered = -1;
constexpr std::int8_t kValid = 0;
constexpr std::int8_t kIgnored = 1;

struct CurveInput {
  const Layout* layout = nullptr;
  const double* overlaps = nullptr;  // per-scan (n_dt, n_gt) blocks
  const std::int8_t* gt_status = nullptr;
  const std::int8_t* dt_status = nullptr;
  const double* dt_score = nullptr;
  double min_overlap = 0.5;
  // AOS: orientation similarity of true positives (both null to skip).
  const double* gt_alpha = nullptr;
  const double* dt_alpha = nullptr;
  // 2D metric: unassigned valid detections covering a DontCare region
  // (over_dt > min_overlap) are not false positives (both null to skip).
  const double* dontcare_overlaps = nullptr;  // intersection / detection area
  const std::uint8_t* gt_is_dontcare = nullptr;
  int num_sample_pts = 41;
};

struct Curve {
  std::int64_t num_valid_gt = 0;
  std::vector<double> thresholds;  // descending
  std::vector<std::int64_t> tp, fp, fn;
  std::vector<double> similarity;  // sum over TPs of (1 + cos(d_alpha)) / 2
};

// TP/FP/FN at each selected score threshold, summed over the batch.
Curve compute_curve(const CurveInput& input, int num_threads);

// KITTI's thinning of the true-positive scores to at most num_sample_pts
// thresholds (docs/method.md §6.1, step 4). `scores` need not be sorted.
std::vector<double> select_thresholds(std::vector<double> scores, std::int64_t num_valid_gt, int num_sample_pts);

// Distance matching: within each scan, detections in order of descending
// score (ties: the later detection first) take the nearest unmatched ground
// truth (BEV centre distance, the first one on ties); a match if that
// distance is < threshold. gt_xy and dt_xy are (n, 2). Returns 1 for a
// matched detection, 0 otherwise.
std::vector<std::uint8_t> distance_match(const Layout& layout, const double* gt_xy, const double* dt_xy,
                                         const double* dt_score, double threshold, int num_threads);

}  // namespace rote::eval
