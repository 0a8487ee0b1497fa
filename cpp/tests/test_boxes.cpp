// Box geometry against closed forms, public values and brute force.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "rote/boxes.hpp"

namespace {

constexpr double kPi = 3.14159265358979323846;

TEST(RectIou, MmcvValues) {
  const rote::Rect a[3] = {{1, 1, 3, 4, 0.5}, {2, 2, 3, 4, 0.6}, {7, 7, 8, 8, 0.4}};
  const rote::Rect b[3] = {{0, 2, 2, 5, 0.3}, {2, 1, 3, 3, 0.5}, {5, 5, 6, 7, 0.4}};
  const double expected[3][3] = {{0.3708, 0.4351, 0.0}, {0.1104, 0.4487, 0.0424}, {0.0, 0.0, 0.3622}};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) EXPECT_NEAR(rote::rect_iou(a[i], b[j]), expected[i][j], 1e-4) << i << "," << j;
}

TEST(RectIou, IdenticalAndSymmetricAtAnyYawAndOffset) {
  for (double offset : {0.0, 1e4, -2.5e5}) {
    for (int k = -40; k <= 40; ++k) {
      const double yaw = k * kPi / 20.0;
      const rote::Rect r{offset + 0.37, offset - 1.21, 4.3, 1.8, yaw};
      EXPECT_NEAR(rote::rect_iou(r, r), 1.0, 1e-12);
      rote::Rect flipped = r;
      flipped.theta += kPi;
      EXPECT_NEAR(rote::rect_iou(r, flipped), 1.0, 1e-12);
      rote::Rect quarter = r;
      quarter.theta += kPi / 2;
      std::swap(quarter.w, quarter.h);
      EXPECT_NEAR(rote::rect_iou(r, quarter), 1.0, 1e-12);
    }
  }
}

TEST(RectIou, TouchingNestedDegenerate) {
  const double yaw = 0.7, c = std::cos(yaw), s = std::sin(yaw);
  const rote::Rect a{0, 0, 4, 2, yaw};
  EXPECT_NEAR(rote::rect_iou(a, rote::Rect{4 * c, 4 * s, 4, 2, yaw}), 0.0, 1e-12);                  // shared edge
  EXPECT_NEAR(rote::rect_iou(a, rote::Rect{4 * c - 2 * s, 4 * s + 2 * c, 4, 2, yaw}), 0.0, 1e-12);  // corner
  EXPECT_NEAR(rote::rect_iou(a, rote::Rect{c, s, 4, 2, yaw}), 3.0 / 5.0, 1e-12);                    // slid along
  EXPECT_NEAR(rote::rect_iou(a, rote::Rect{0.1, 0.0, 1, 0.5, yaw + 0.3}), 0.5 / 8.0, 1e-12);        // nested
  EXPECT_EQ(rote::rect_iou(a, rote::Rect{0, 0, 0, 2, yaw}), 0.0);
  EXPECT_EQ(rote::rect_iou(rote::Rect{0, 0, 2, 0, 0}, rote::Rect{0, 0, 2, 0, 0}), 0.0);
  EXPECT_EQ(rote::rect_iou(a, rote::Rect{100, 0, 4, 2, yaw}), 0.0);
}

// Monte Carlo estimate of the intersection area, for random pairs.
double mc_intersection(const rote::Rect& a, const rote::Rect& b, std::mt19937& rng) {
  auto inside = [](const rote::Rect& r, double x, double y) {
    const double dx = x - r.cx, dy = y - r.cy, c = std::cos(r.theta), s = std::sin(r.theta);
    return std::abs(dx * c + dy * s) <= r.w / 2 && std::abs(-dx * s + dy * c) <= r.h / 2;
  };
  const double ra = std::hypot(a.w, a.h) / 2;
  std::uniform_real_distribution<double> ux(a.cx - ra, a.cx + ra), uy(a.cy - ra, a.cy + ra);
  const int n = 200000;
  int hit = 0;
  for (int i = 0; i < n; ++i) {
    const double x = ux(rng), y = uy(rng);
    hit += inside(a, x, y) && inside(b, x, y);
  }
  return 4 * ra * ra * hit / n;
}

TEST(RectIou, RandomPairsAgreeWithMonteCarloAndAreSymmetric) {
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> pos(-2, 2), size(0.5, 4), yaw(-kPi, kPi);
  for (int t = 0; t < 20; ++t) {
    const rote::Rect a{pos(rng), pos(rng), size(rng), size(rng), yaw(rng)};
    const rote::Rect b{pos(rng), pos(rng), size(rng), size(rng), yaw(rng)};
    const double area = rote::rect_intersection_area(a, b);
    EXPECT_NEAR(area, rote::rect_intersection_area(b, a), 1e-12);
    EXPECT_NEAR(area, mc_intersection(a, b, rng), 0.05 + 0.02 * area);
  }
}

TEST(BoxIou, Mmdet3dValuesAndValidation) {
  // z at the bottom in the public test; centre = z + dz / 2.
  double a[7] = {1.8, -2.5, -1.8 + 1.65 / 2, 1.75, 3.39, 1.65, -1.6615927};
  double b[7] = {1.2, -3.0, -1.9 + 1.7 / 2, 1.8, 3.4, 1.7, -1.9};
  EXPECT_NEAR(rote::box_iou(a, b, true), 0.3710, 1e-4);
  double c[7] = {8.9, -2.5, -1.6 + 1.57 / 2, 1.54, 4.01, 1.57, -1.5215927};
  double d[7] = {8.1, -2.9, -1.8 + 1.6 / 2, 1.5, 4.1, 1.6, -1.8};
  EXPECT_NEAR(rote::box_iou(c, d, true), 0.3322, 1e-4);
  EXPECT_NEAR(rote::box_iou(a, a, true), 1.0, 1e-12);
  double stacked[7] = {1.8, -2.5, a[2] + 1.65, 1.75, 3.39, 1.65, -1.6615927};  // touching on top
  EXPECT_EQ(rote::box_iou(a, stacked, true), 0.0);
  EXPECT_NEAR(rote::box_iou(a, stacked, false), 1.0, 1e-12);
  double bad[7] = {0, 0, NAN, 1, 1, 1, 0};
  EXPECT_THROW(rote::check_boxes(bad, 1, 7, 3, 3, "boxes"), rote::InvalidArgument);
  double neg[7] = {0, 0, 0, 1, -1, 1, 0};
  EXPECT_THROW(rote::check_boxes(neg, 1, 7, 3, 3, "boxes"), rote::InvalidArgument);
  EXPECT_NO_THROW(rote::check_boxes(a, 1, 7, 3, 3, "boxes"));
}

bool brute_inside(const double* b, const float* p) {
  const double dx = double(p[0]) - b[0], dy = double(p[1]) - b[1];
  const double c = std::cos(b[6]), s = std::sin(b[6]);
  const double lx = dx * c + dy * s, ly = -dx * s + dy * c;
  return std::abs(double(p[2]) - b[2]) <= b[5] / 2 && std::abs(lx) < b[3] / 2 && std::abs(ly) < b[4] / 2;
}

TEST(PointsInBoxes, MatchesBruteForce) {
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> pos(-20, 20), size(0.3, 6), yaw(-kPi, kPi), z(-1, 1);
  std::vector<double> boxes;
  for (int k = 0; k < 60; ++k) {
    const double row[7] = {pos(rng), pos(rng), z(rng), size(rng), size(rng), size(rng), yaw(rng)};
    boxes.insert(boxes.end(), row, row + 7);
  }
  std::uniform_real_distribution<float> pf(-24, 24), pz(-3, 3);
  std::vector<float> pts;
  for (int i = 0; i < 20000; ++i) {
    pts.push_back(pf(rng));
    pts.push_back(pf(rng));
    pts.push_back(pz(rng));
  }
  const rote::PointView view{pts.data(), 20000, 3};
  const auto first = rote::points_in_boxes(view, boxes.data(), 60, 2);
  const auto lists = rote::box_point_indices(view, boxes.data(), 60, 2);
  std::vector<std::vector<std::int64_t>> expected(60);
  int multi = 0;
  for (std::int64_t i = 0; i < 20000; ++i) {
    int want = -1, count = 0;
    for (int k = 0; k < 60; ++k) {
      if (brute_inside(&boxes[7 * k], &pts[3 * i])) {
        if (want < 0) want = k;
        expected[k].push_back(i);
        ++count;
      }
    }
    multi += count > 1;
    ASSERT_EQ(first[i], want) << "point " << i;
  }
  EXPECT_GT(multi, 0);
  for (int k = 0; k < 60; ++k) {
    std::vector<std::int64_t> got(lists.indices.begin() + lists.offsets[k],
                                  lists.indices.begin() + lists.offsets[k + 1]);
    EXPECT_EQ(got, expected[k]) << "box " << k;
  }
}

TEST(Nms, GreedyByScore) {
  // Three overlapping boxes in a row, one far away; ties keep the lower index.
  const double boxes[4 * 7] = {0, 0, 0, 4, 2, 1.5, 0, 1,  0, 0, 4, 2, 1.5, 0,
                               2, 0, 0, 4, 2, 1.5, 0, 50, 0, 0, 4, 2, 1.5, 0};
  const double scores[4] = {0.5, 0.9, 0.5, 0.1};
  // IoU(0,1) = IoU(1,2) = 3/5, IoU(0,2) = 2/6.
  EXPECT_EQ(rote::nms(boxes, 4, scores, 0.5, false, 1), (std::vector<std::int64_t>{1, 3}));
  EXPECT_EQ(rote::nms(boxes, 4, scores, 0.7, false, 1), (std::vector<std::int64_t>{1, 0, 2, 3}));
  const double tied[4] = {0.5, 0.1, 0.5, 0.1};
  EXPECT_EQ(rote::nms(boxes, 4, tied, 0.5, true, 1), (std::vector<std::int64_t>{0, 2, 3}));
  EXPECT_TRUE(rote::nms(boxes, 0, scores, 0.5, false, 1).empty());
  // max_keep: the first ones of the full result.
  EXPECT_EQ(rote::nms(boxes, 4, scores, 0.7, false, 1, 2), (std::vector<std::int64_t>{1, 0}));
  EXPECT_EQ(rote::nms(boxes, 4, scores, 0.7, false, 1, 9), (std::vector<std::int64_t>{1, 0, 2, 3}));
  EXPECT_TRUE(rote::nms(boxes, 4, scores, 0.7, false, 1, 0).empty());
}

}  // namespace
