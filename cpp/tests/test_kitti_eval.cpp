// KITTI matching loop and distance matching on hand-made scenes with known answers.
#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include "rote/kitti_eval.hpp"

namespace {

using rote::eval::Curve;
using rote::eval::CurveInput;
using rote::eval::Layout;

TEST(SelectThresholds, PerfectDetectionKeepsEveryScoreUpTo40) {
  for (int n = 1; n <= 40; ++n) {
    std::vector<double> scores;
    for (int i = 0; i < n; ++i) scores.push_back(0.01 * (i + 1));
    const auto kept = rote::eval::select_thresholds(scores, n, 41);
    ASSERT_EQ(static_cast<int>(kept.size()), n) << n;
    EXPECT_DOUBLE_EQ(kept.front(), 0.01 * n);  // descending
    EXPECT_DOUBLE_EQ(kept.back(), 0.01);
  }
  std::vector<double> many;
  for (int i = 0; i < 1000; ++i) many.push_back(i / 1000.0);
  const auto kept = rote::eval::select_thresholds(many, 1000, 41);
  EXPECT_EQ(kept.size(), 41u);
  EXPECT_DOUBLE_EQ(kept.back(), 0.0);  // the last score is always kept
  EXPECT_TRUE(rote::eval::select_thresholds(many, 0, 41).empty());
}

// One scan: 3 ground truths (valid, ignored, DontCare) and 4 detections.
struct Scene {
  Layout layout;
  std::vector<double> overlaps, dontcare;
  std::vector<std::int8_t> gt_status{0, 1, -1}, dt_status{0, 0, 0, 1};
  std::vector<std::uint8_t> is_dc{0, 0, 1};
  std::vector<double> score{0.9, 0.8, 0.7, 0.95};
  std::vector<double> gt_alpha{0.0, 0.0, 0.0}, dt_alpha{0.5, 0.0, 0.0, 0.0};
  Scene() {
    const std::int64_t g = 3, d = 4;
    layout = rote::eval::make_layout(&g, &d, 1);
    // rows = detections, columns = ground truths
    overlaps = {0.9,  0.0, 0.0,   // det 0 on the valid gt
                0.6,  0.8, 0.0,   // det 1 on the ignored gt
                0.0,  0.0, 0.0,   // det 2 alone (FP unless DontCare)
                0.75, 0.0, 0.0};  // det 3: ignored detection on the valid gt
    dontcare = {0, 0, 0, 0, 0, 0, 0, 0, 0.9, 0, 0, 0};
  }
  CurveInput input(bool with_dontcare) {
    CurveInput in;
    in.layout = &layout;
    in.overlaps = overlaps.data();
    in.gt_status = gt_status.data();
    in.dt_status = dt_status.data();
    in.dt_score = score.data();
    in.min_overlap = 0.7;
    in.gt_alpha = gt_alpha.data();
    in.dt_alpha = dt_alpha.data();
    if (with_dontcare) {
      in.dontcare_overlaps = dontcare.data();
      in.gt_is_dontcare = is_dc.data();
    }
    return in;
  }
};

TEST(ComputeCurve, HandMadeScene) {
  Scene s;
  const Curve c = rote::eval::compute_curve(s.input(false), 2);
  // Pass 1: the valid gt takes the highest-scoring candidate, det 3 (ignored)
  // -> no threshold from it; so there is no true-positive score at all.
  EXPECT_EQ(c.num_valid_gt, 1);
  EXPECT_TRUE(c.thresholds.empty());

  // With det 3 valid, pass 1 matches it (score 0.95); pass 2 at 0.95 sees
  // only det 3 -> TP; dets 0-2 are below the threshold.
  s.dt_status[3] = 0;
  const Curve c2 = rote::eval::compute_curve(s.input(false), 1);
  ASSERT_EQ(c2.thresholds.size(), 1u);
  EXPECT_DOUBLE_EQ(c2.thresholds[0], 0.95);
  EXPECT_EQ(c2.tp[0], 1);
  EXPECT_EQ(c2.fp[0], 0);
  EXPECT_EQ(c2.fn[0], 0);
  EXPECT_NEAR(c2.similarity[0], 1.0, 1e-15);
}

TEST(ComputeCurve, LargestOverlapWinsAndDontCareAbsorbs) {
  Scene s;
  s.dt_status[3] = 0;
  s.score = {0.9, 0.8, 0.7, 0.5};  // pass 1: gt 0 takes det 0 (highest score)
  Curve c = rote::eval::compute_curve(s.input(false), 1);
  ASSERT_EQ(c.thresholds.size(), 1u);
  EXPECT_DOUBLE_EQ(c.thresholds[0], 0.9);
  // At 0.9 only det 0 is alive: TP with alpha difference 0.5.
  EXPECT_EQ(c.tp[0], 1);
  EXPECT_NEAR(c.similarity[0], (1 + std::cos(0.5)) / 2, 1e-15);

  // Two valid ground truths give two thresholds; check the matching, FP
  // and DontCare logic at the lower one.
  const std::int64_t g = 3, d = 4;
  s.layout = rote::eval::make_layout(&g, &d, 1);
  s.gt_status = {0, 0, -1};
  s.overlaps = {0.9, 0.0, 0.0, 0.0, 0.8, 0.0, 0.0, 0.0, 0.0, 0.95, 0.0, 0.0};
  c = rote::eval::compute_curve(s.input(false), 1);
  ASSERT_EQ(c.thresholds.size(), 2u);  // 0.9 (gt 0 <- det 0) and 0.8 (gt 1 <- det 1)
  // At 0.8 det 3 (score 0.5) is dropped: gt 0 <- det 0, gt 1 <- det 1; det 2 is below.
  EXPECT_EQ(c.tp[1], 2);
  EXPECT_EQ(c.fp[1], 0);
  s.score = {0.9, 0.8, 0.85, 0.85};
  c = rote::eval::compute_curve(s.input(false), 1);
  ASSERT_EQ(c.thresholds.size(), 2u);
  // At 0.8 everything is alive: gt 0 takes det 3 (largest overlap), det 0 and
  // det 2 are false positives.
  EXPECT_EQ(c.tp[1], 2);
  EXPECT_EQ(c.fp[1], 2);
  c = rote::eval::compute_curve(s.input(true), 1);
  EXPECT_EQ(c.fp[1], 1);  // det 2 lies in the DontCare region
}

TEST(Layout, RejectsNegativeCounts) {
  const std::int64_t g[2] = {1, -1}, d[2] = {0, 0};
  EXPECT_THROW(rote::eval::make_layout(g, d, 2), rote::InvalidArgument);
}

TEST(DistanceMatch, NuscenesExample) {
  // GT car2 at (3, 3); predictions car1 (1, 1) score 1.0 and car2 score 0.7.
  const std::int64_t g = 1, d = 2;
  const Layout l = rote::eval::make_layout(&g, &d, 1);
  const double gt[2] = {3, 3}, dt[4] = {1, 1, 3, 3}, score[2] = {1.0, 0.7};
  const auto m = rote::eval::distance_match(l, gt, dt, score, 2.0, 1);
  EXPECT_EQ(m, (std::vector<std::uint8_t>{0, 1}));
  const auto far = rote::eval::distance_match(l, gt, dt, score, 3.0, 1);
  EXPECT_EQ(far, (std::vector<std::uint8_t>{1, 0}));  // the higher score takes it first
}

}  // namespace
