// Point index ops against brute-force references, on random and adversarial
// clouds, on every code path (serial and point-parallel FPS, chunked
// ball query, m < 3 neighbours, box sampling modes).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>
#include <vector>

#include "rote/point_ops.hpp"

namespace {

using Cloud = std::vector<float>;  // (batch, n, 3) row-major

Cloud random_cloud(std::int64_t count, float extent, std::mt19937& rng) {
  std::uniform_real_distribution<float> u(0.0f, extent);
  Cloud c(3 * count);
  for (float& v : c) v = u(rng);
  return c;
}

double dist2(const float* p, const float* q) {
  const double dx = double(p[0]) - q[0], dy = double(p[1]) - q[1], dz = double(p[2]) - q[2];
  return dx * dx + dy * dy + dz * dz;
}

std::vector<std::int64_t> brute_fps(const float* xyz, std::int64_t n, std::int64_t npoint) {
  std::vector<double> mind(n, std::numeric_limits<double>::infinity());
  std::vector<std::int64_t> out{0};
  while (static_cast<std::int64_t>(out.size()) < npoint) {
    std::int64_t best = 0;
    for (std::int64_t j = 0; j < n; ++j) {
      mind[j] = std::min(mind[j], dist2(xyz + 3 * j, xyz + 3 * out.back()));
      if (mind[j] > mind[best]) best = j;
    }
    out.push_back(best);
  }
  return out;
}

TEST(FurthestPointSample, MatchesBruteForceOnBothPaths) {
  std::mt19937 rng(1);
  for (std::int64_t n : {1, 7, 1000, 9000}) {
    const std::int64_t batch = 2, npoint = std::min<std::int64_t>(n, 150);
    const Cloud xyz = random_cloud(batch * n, 10.0f, rng);
    for (int threads : {1, 2}) {
      std::vector<std::int64_t> got(batch * npoint);
      rote::furthest_point_sample(xyz.data(), batch, n, npoint, got.data(), threads);
      for (std::int64_t b = 0; b < batch; ++b) {
        const auto want = brute_fps(xyz.data() + b * n * 3, n, npoint);
        ASSERT_EQ(std::vector<std::int64_t>(got.begin() + b * npoint, got.begin() + (b + 1) * npoint), want)
            << "n " << n << " threads " << threads << " cloud " << b;
        // A single cloud (split over the threads when n is large) agrees.
        std::vector<std::int64_t> one(npoint);
        rote::furthest_point_sample(xyz.data() + b * n * 3, 1, n, npoint, one.data(), threads);
        ASSERT_EQ(one, want);
      }
    }
  }
}

TEST(FurthestPointSample, DuplicatesAndAllOfThem) {
  // Two locations, alternating: 0, 1, then the lowest index at distance 0.
  Cloud xyz;
  for (int i = 0; i < 10; ++i) xyz.insert(xyz.end(), {float(i % 2), 0.0f, 0.0f});
  std::vector<std::int64_t> got(10);
  rote::furthest_point_sample(xyz.data(), 1, 10, 10, got.data(), 1);
  EXPECT_EQ(got, (std::vector<std::int64_t>{0, 1, 0, 0, 0, 0, 0, 0, 0, 0}));
  std::mt19937 rng(2);
  const Cloud distinct = random_cloud(500, 1.0f, rng);
  std::vector<std::int64_t> all(500);
  rote::furthest_point_sample(distinct.data(), 1, 500, 500, all.data(), 2);
  std::sort(all.begin(), all.end());
  for (std::int64_t i = 0; i < 500; ++i) ASSERT_EQ(all[i], i);
}

TEST(FurthestPointSample, RejectsBadSizes) {
  Cloud xyz(30, 0.0f);
  std::vector<std::int64_t> out(20);
  EXPECT_THROW(rote::furthest_point_sample(xyz.data(), 1, 10, 11, out.data(), 1), rote::InvalidArgument);
  EXPECT_THROW(rote::furthest_point_sample(xyz.data(), 1, 10, 0, out.data(), 1), rote::InvalidArgument);
  EXPECT_THROW(rote::furthest_point_sample(xyz.data(), 1, 0, 1, out.data(), 1), rote::InvalidArgument);
  EXPECT_THROW(rote::furthest_point_sample(xyz.data(), 0, 10, 1, out.data(), 1), rote::InvalidArgument);
}

void expect_ball_query_matches(const Cloud& xyz, const Cloud& queries, std::int64_t batch, double radius,
                               std::int64_t nsample) {
  const std::int64_t n = xyz.size() / 3 / batch, m = queries.size() / 3 / batch;
  std::vector<std::int64_t> idx(batch * m * nsample, -7);
  std::vector<std::uint8_t> found(batch * m, 9);
  rote::ball_query(xyz.data(), batch, n, queries.data(), m, radius, nsample, idx.data(), found.data(), 2);
  for (std::int64_t b = 0; b < batch; ++b) {
    for (std::int64_t q = 0; q < m; ++q) {
      std::vector<std::int64_t> want;
      for (std::int64_t j = 0; j < n && static_cast<std::int64_t>(want.size()) < nsample; ++j) {
        if (dist2(&xyz[3 * (b * n + j)], &queries[3 * (b * m + q)]) < radius * radius) want.push_back(j);
      }
      ASSERT_EQ(found[b * m + q], want.empty() ? 0 : 1);
      const std::int64_t pad = want.empty() ? 0 : want[0];
      want.resize(nsample, pad);
      const std::int64_t* row = &idx[(b * m + q) * nsample];
      ASSERT_EQ(std::vector<std::int64_t>(row, row + nsample), want) << "cloud " << b << " query " << q;
    }
  }
}

TEST(BallQuery, MatchesBruteForceOnGridAndTree) {
  std::mt19937 rng(3);
  const Cloud xyz = random_cloud(2 * 3000, 10.0f, rng);
  Cloud queries(xyz.begin(), xyz.begin() + 3 * 2500);  // chunked: more than one chunk per cloud
  const Cloud extra = random_cloud(2 * 200, 12.0f, rng);
  queries.insert(queries.end(), extra.begin(), extra.end());
  for (double r : {0.2, 1.0, 3.0}) expect_ball_query_matches(xyz, queries, 2, r, 16);
  // a radius tiny against the cloud's span
  expect_ball_query_matches(xyz, queries, 2, 1e-6, 4);
  expect_ball_query_matches(xyz, queries, 2, 0.5, 1);
}

TEST(BallQuery, RadiusIsStrictAndRowsPad) {
  const Cloud xyz{0, 0, 0, 1, 0, 0, 0.5f, 0, 0, 0, 0, 0};
  const Cloud queries{0, 0, 0, 9, 9, 9};
  std::vector<std::int64_t> idx(2 * 4);
  std::vector<std::uint8_t> found(2);
  rote::ball_query(xyz.data(), 1, 4, queries.data(), 2, 1.0, 4, idx.data(), found.data(), 1);
  EXPECT_EQ(idx, (std::vector<std::int64_t>{0, 2, 3, 0, 0, 0, 0, 0}));
  EXPECT_EQ(found, (std::vector<std::uint8_t>{1, 0}));
  EXPECT_THROW(rote::ball_query(xyz.data(), 1, 4, queries.data(), 2, 0.0, 4, idx.data(), found.data(), 1),
               rote::InvalidArgument);
  EXPECT_THROW(rote::ball_query(xyz.data(), 1, 4, queries.data(), 2, 1.0, 0, idx.data(), found.data(), 1),
               rote::InvalidArgument);
}

TEST(ThreeNN, MatchesBruteForceAndPadsSmallSets) {
  std::mt19937 rng(4);
  for (std::int64_t m : {1, 2, 3, 500}) {
    const std::int64_t batch = 2, n = 300;
    const Cloud unknown = random_cloud(batch * n, 5.0f, rng);
    const Cloud known = random_cloud(batch * m, 5.0f, rng);
    std::vector<float> dist(batch * n * 3);
    std::vector<std::int64_t> idx(batch * n * 3);
    rote::three_nn(unknown.data(), batch, n, known.data(), m, dist.data(), idx.data(), 2);
    for (std::int64_t b = 0; b < batch; ++b) {
      for (std::int64_t i = 0; i < n; ++i) {
        std::vector<std::pair<double, std::int64_t>> all;
        for (std::int64_t j = 0; j < m; ++j)
          all.emplace_back(dist2(&unknown[3 * (b * n + i)], &known[3 * (b * m + j)]), j);
        std::sort(all.begin(), all.end());
        while (all.size() < 3) all.push_back(all.back());
        for (int t = 0; t < 3; ++t) {
          ASSERT_EQ(idx[3 * (b * n + i) + t], all[t].second) << "m " << m;
          ASSERT_EQ(dist[3 * (b * n + i) + t], static_cast<float>(std::sqrt(all[t].first)));
        }
      }
    }
  }
}

TEST(RoiPoolIndices, SamplesInsidePointsInEveryMode) {
  // Points 0..9 on a line inside an axis-aligned box; point 10 on its +x face.
  Cloud pts;
  for (int i = 0; i < 10; ++i) pts.insert(pts.end(), {0.1f * float(i), 0.0f, 0.0f});
  pts.insert(pts.end(), {2.0f, 0.0f, 0.0f});
  const std::vector<double> boxes{
      0.5, 0,  0, 3.0,  1, 1, 0,  // face at x = 2: 0..9 inside, 10 outside (strict)
      0.5, 0,  0, 3.0,  1, 1, 0,  // same box
      50,  50, 0, 1,    1, 1, 0,  // empty
      0.0, 0,  0, 0.25, 1, 1, 0,  // points 0, 1 (|x| < 0.125)
  };
  const std::int64_t k = 4;
  std::vector<std::int64_t> idx(k * 5);
  std::vector<std::uint8_t> empty(k);
  rote::roi_pool_indices(pts.data(), 1, 11, boxes.data(), k, 5, 0.0, false, 0, idx.data(), empty.data(), 2);
  EXPECT_EQ(idx, (std::vector<std::int64_t>{0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 0, 0, 0, 0, 0, 1, 0, 1, 0}));
  EXPECT_EQ(empty, (std::vector<std::uint8_t>{0, 0, 1, 0}));
  // Enlarged by 0.05 the first box reaches past x = 2 and takes point 10.
  std::vector<std::int64_t> big(k * 11);
  rote::roi_pool_indices(pts.data(), 1, 11, boxes.data(), k, 11, 0.05, false, 0, big.data(), empty.data(), 1);
  EXPECT_EQ(big[10], 10);
  // Random mode: distinct, ascending, inside; boxes 0 and 1 draw differently
  // for some seed; the same seed gives the same result on any thread count.
  bool differ = false;
  for (std::uint64_t seed = 0; seed < 20; ++seed) {
    std::vector<std::int64_t> a(k * 5), b(k * 5);
    rote::roi_pool_indices(pts.data(), 1, 11, boxes.data(), k, 5, 0.0, true, seed, a.data(), empty.data(), 1);
    rote::roi_pool_indices(pts.data(), 1, 11, boxes.data(), k, 5, 0.0, true, seed, b.data(), empty.data(), 2);
    ASSERT_EQ(a, b);
    for (int r = 0; r < 2; ++r) {
      for (int j = 0; j < 5; ++j) {
        ASSERT_GE(a[r * 5 + j], 0);
        ASSERT_LE(a[r * 5 + j], 9);
        if (j) ASSERT_LT(a[r * 5 + j - 1], a[r * 5 + j]);
      }
    }
    differ = differ || !std::equal(a.begin(), a.begin() + 5, a.begin() + 5);
    // Boxes with fewer points than num_sampled do not depend on the mode.
    EXPECT_EQ(std::vector<std::int64_t>(a.begin() + 10, a.end()),
              std::vector<std::int64_t>(idx.begin() + 10, idx.end()));
  }
  EXPECT_TRUE(differ);
}

TEST(RoiPoolIndices, RejectsBadInput) {
  const Cloud pts{0, 0, 0};
  std::vector<double> boxes{0, 0, 0, 1, 1, 1, 0};
  std::vector<std::int64_t> idx(4);
  std::vector<std::uint8_t> empty(1);
  EXPECT_THROW(rote::roi_pool_indices(pts.data(), 1, 1, boxes.data(), 1, 0, 0.0, false, 0, idx.data(), empty.data(), 1),
               rote::InvalidArgument);
  EXPECT_THROW(
      rote::roi_pool_indices(pts.data(), 1, 1, boxes.data(), 1, 4, -1.0, false, 0, idx.data(), empty.data(), 1),
      rote::InvalidArgument);
  boxes[3] = -1.0;
  EXPECT_THROW(rote::roi_pool_indices(pts.data(), 1, 1, boxes.data(), 1, 4, 0.0, false, 0, idx.data(), empty.data(), 1),
               rote::InvalidArgument);
}

}  // namespace
