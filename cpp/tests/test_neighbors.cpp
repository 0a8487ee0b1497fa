// RadiusGrid, KDTree and TraversalIndex against brute force on random and
// adversarial clouds.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>

#include "rote/aggregate.hpp"
#include "rote/kdtree.hpp"
#include "rote/ppscore.hpp"
#include "rote/radius_grid.hpp"

namespace {

using Cloud = std::vector<float>;

rote::PointView view(const Cloud& c) { return rote::PointView{c.data(), static_cast<std::int64_t>(c.size() / 3), 3}; }

Cloud random_cloud(int n, float extent, std::mt19937& rng, float offset = 0.0f) {
  std::uniform_real_distribution<float> u(0.0f, extent);
  Cloud c(3 * n);
  for (float& v : c) v = u(rng) + offset;
  return c;
}

std::int32_t brute_count(const Cloud& pts, const float* q, double r) {
  std::int32_t n = 0;
  for (std::size_t j = 0; j < pts.size(); j += 3) {
    const double dx = double(pts[j]) - q[0], dy = double(pts[j + 1]) - q[1], dz = double(pts[j + 2]) - q[2];
    n += dx * dx + dy * dy + dz * dz < r * r;
  }
  return n;
}

void expect_counts_match(const Cloud& pts, const Cloud& queries, double r) {
  rote::RadiusGrid grid(view(pts), r);
  rote::KDTree tree(view(pts), 4);
  std::vector<std::int32_t> got(queries.size() / 3), got_tree(queries.size() / 3);
  grid.count(view(queries), got.data());
  tree.count_radius(view(queries), &r, false, got_tree.data());
  const rote::NeighborLists lists = grid.search(view(queries));
  for (std::size_t i = 0; i < got.size(); ++i) {
    const std::int32_t want = brute_count(pts, &queries[3 * i], r);
    ASSERT_EQ(got[i], want) << "grid, query " << i;
    ASSERT_EQ(got_tree[i], want) << "kdtree, query " << i;
    ASSERT_EQ(lists.offsets[i + 1] - lists.offsets[i], want) << "grid search, query " << i;
  }
}

TEST(RadiusGrid, MatchesBruteForceOnRandomClouds) {
  std::mt19937 rng(1);
  for (int trial = 0; trial < 5; ++trial) {
    expect_counts_match(random_cloud(3000, 5.0f, rng), random_cloud(500, 5.0f, rng), 0.3);
  }
}

TEST(RadiusGrid, LargeCloudOnHugePageBlocks) {
  // 400,000 points: the index arrays exceed kLargeBlock and take the
  // 2 MiB-aligned allocation path; counts must not care.
  std::mt19937 rng(7);
  const Cloud pts = random_cloud(400000, 40.0f, rng);
  const Cloud queries = random_cloud(300, 40.0f, rng);
  rote::RadiusGrid grid(view(pts), 0.5, /*keep_indices=*/true);
  std::vector<std::int32_t> got(queries.size() / 3);
  grid.count(view(queries), got.data());
  for (std::size_t i = 0; i < got.size(); ++i) ASSERT_EQ(got[i], brute_count(pts, &queries[3 * i], 0.5)) << i;
  rote::UninitializedVector<float> block(rote::kLargeBlock / sizeof(float) + 1);
  EXPECT_EQ(reinterpret_cast<std::uintptr_t>(block.data()) % (std::uintptr_t(2) << 20), 0u);
}

TEST(RadiusGrid, FarFromOriginAndDuplicates) {
  std::mt19937 rng(2);
  Cloud pts = random_cloud(2000, 3.0f, rng, 1.0e4f);
  pts.insert(pts.end(), pts.begin(), pts.begin() + 300);  // 100 duplicated points
  expect_counts_match(pts, random_cloud(400, 3.0f, rng, 1.0e4f), 0.3);
}

TEST(RadiusGrid, TiesAtTheRadiusAreExcluded) {
  // Points at exactly r along each axis, and just inside.
  const float r = 0.25f;  // exactly representable
  Cloud pts = {r, 0, 0, 0, r, 0, 0, 0, -r, std::nextafter(r, 0.0f), 0, 0};
  Cloud q = {0, 0, 0};
  rote::RadiusGrid grid(view(pts), r);
  std::int32_t c = -1;
  grid.count(view(q), &c);
  EXPECT_EQ(c, 1);
}

TEST(RadiusGrid, EmptyCloudAndEmptyQueries) {
  Cloud none;
  Cloud q = {0, 0, 0, 1, 1, 1};
  rote::RadiusGrid grid(view(none), 0.5);
  std::vector<std::int32_t> c(2, -1);
  grid.count(view(q), c.data());
  EXPECT_EQ(c[0], 0);
  EXPECT_EQ(c[1], 0);
  rote::RadiusGrid grid2(view(q), 0.5);
  grid2.count(view(none), nullptr);
}

TEST(RadiusGrid, RejectsBadRadius) {
  Cloud pts = {0, 0, 0};
  EXPECT_THROW(rote::RadiusGrid(view(pts), 0.0), rote::InvalidArgument);
  EXPECT_THROW(rote::RadiusGrid(view(pts), -1.0), rote::InvalidArgument);
}

TEST(KDTree, KnnMatchesBruteForce) {
  std::mt19937 rng(3);
  const Cloud pts = random_cloud(1000, 4.0f, rng);
  const Cloud q = random_cloud(100, 4.0f, rng);
  rote::KDTree tree(view(pts), 8);
  const int k = 7;
  std::vector<std::int64_t> idx(100 * k);
  std::vector<double> dist(100 * k);
  tree.knn(view(q), k, idx.data(), dist.data());
  for (int i = 0; i < 100; ++i) {
    std::vector<std::pair<double, std::int64_t>> all;
    for (std::int64_t j = 0; j < 1000; ++j) {
      const double dx = double(pts[3 * j]) - q[3 * i], dy = double(pts[3 * j + 1]) - q[3 * i + 1],
                   dz = double(pts[3 * j + 2]) - q[3 * i + 2];
      all.emplace_back(dx * dx + dy * dy + dz * dz, j);
    }
    std::sort(all.begin(), all.end());
    for (int j = 0; j < k; ++j) ASSERT_EQ(idx[i * k + j], all[j].second);
  }
}

TEST(TraversalIndex, CountsAndScoresMatchBruteForce) {
  std::mt19937 rng(4);
  std::vector<Cloud> travs;
  for (int t = 0; t < 4; ++t) travs.push_back(random_cloud(1500 + 300 * t, 4.0f, rng));
  travs.push_back(Cloud{});  // an empty traversal counts 0
  std::vector<rote::PointView> views;
  for (const Cloud& c : travs) views.push_back(view(c));
  const Cloud q = random_cloud(300, 4.0f, rng);
  rote::TraversalIndex index(views, 0.3);
  std::vector<std::int32_t> counts(300 * 5);
  std::vector<float> tau(300);
  index.counts(view(q), counts.data());
  index.ppscore(view(q), tau.data());
  for (int i = 0; i < 300; ++i) {
    std::vector<std::int32_t> want(5);
    for (int t = 0; t < 5; ++t) {
      want[t] = brute_count(travs[t], &q[3 * i], 0.3);
      ASSERT_EQ(counts[5 * i + t], want[t]);
    }
    double total = 0, h = 0;
    for (int t = 0; t < 5; ++t) total += want[t];
    for (int t = 0; t < 5; ++t) {
      if (want[t] > 0) h -= want[t] / total * std::log(want[t] / total);
    }
    const double expect = total > 0 ? h / std::log(5.0) : 0.0;
    ASSERT_NEAR(tau[i], expect, 1e-6);
  }
}

TEST(TraversalIndex, RefusesFewerThanTwoTraversals) {
  Cloud c = {0, 0, 0};
  std::vector<rote::PointView> one{view(c)};
  EXPECT_THROW(rote::TraversalIndex(one, 0.3), rote::InvalidArgument);
}

TEST(EntropyScore, UniformIsOneAndSingleIsZero) {
  const std::int32_t uniform[4] = {3, 3, 3, 3};
  const std::int32_t single[4] = {0, 7, 0, 0};
  const std::int32_t none[4] = {0, 0, 0, 0};
  EXPECT_NEAR(rote::entropy_score(uniform, 4), 1.0f, 1e-6);
  EXPECT_EQ(rote::entropy_score(single, 4), 0.0f);
  EXPECT_EQ(rote::entropy_score(none, 4), 0.0f);
}

TEST(EntropyScore, OneOccupiedTraversalIsExactlyZero) {
  // log S - S log S / S left ~1e-16 for 158 of the counts 1..2000 (23, 39, ...).
  for (std::int32_t n = 1; n <= 2000; ++n) {
    const std::int32_t counts[3] = {0, n, 0};
    ASSERT_EQ(rote::entropy_score(counts, 3), 0.0f) << "n = " << n;
  }
}

TEST(Aggregate, TransformsIntoReferenceFrame) {
  // Frame 0 at world origin, frame 1 translated by +10 in x; reference at +10.
  Cloud f0 = {1, 0, 0, 0.5f, 0.5f, 0};  // second point is ego (|x|,|y| < 1)
  Cloud f1 = {2, 0, 0};
  std::vector<rote::PointView> frames{view(f0), view(f1)};
  double poses[32] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 1, 0, 0, 10, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  double ref[16] = {1, 0, 0, 10, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  rote::AggregateOptions opt;
  opt.ego_half = {1.0, 1.0};
  const std::vector<float> out = rote::aggregate_traversal(frames, poses, ref, opt);
  ASSERT_EQ(out.size(), 6u);
  EXPECT_FLOAT_EQ(out[0], -9.0f);
  EXPECT_FLOAT_EQ(out[3], 2.0f);
}

}  // namespace
