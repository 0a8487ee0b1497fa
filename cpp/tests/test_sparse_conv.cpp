// Voxelization and sparse-conv rule books against std::map references, on
// random grids (serial and threaded paths) and adversarial sites (borders,
// a single site, no site, batches).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <map>
#include <random>
#include <set>
#include <tuple>
#include <vector>

#include "rote/sparse_conv.hpp"
#include "rote/voxelize.hpp"

namespace {

using rote::Dims3;
using Site = std::array<std::int32_t, 4>;
using Pairs = std::vector<std::vector<std::pair<std::int32_t, std::int32_t>>>;  // per offset

std::vector<std::int32_t> random_sites(std::int64_t m, std::int64_t batch, const Dims3& shape, std::mt19937& rng) {
  std::set<Site> seen;
  std::vector<std::int32_t> out;
  while (static_cast<std::int64_t>(seen.size()) < m) {
    Site s{std::int32_t(rng() % batch), std::int32_t(rng() % shape[0]), std::int32_t(rng() % shape[1]),
           std::int32_t(rng() % shape[2])};
    if (seen.insert(s).second) out.insert(out.end(), s.begin(), s.end());
  }
  return out;
}

Pairs pairs_of(const rote::RuleBook& book) {
  Pairs p(book.kernel_volume);
  for (std::int64_t k = 0; k < book.kernel_volume; ++k) {
    for (std::int64_t j = book.offsets[k]; j < book.offsets[k + 1]; ++j)
      p[k].push_back({book.in_rows[j], book.out_rows[j]});
  }
  return p;
}

// Reference submanifold: for each output o (in row order) and offset, look the
// neighbour up in a std::map.
Pairs reference_subm(const std::vector<std::int32_t>& idx, const Dims3& kernel) {
  std::map<Site, std::int32_t> row;
  const std::int32_t m = std::int32_t(idx.size() / 4);
  for (std::int32_t i = 0; i < m; ++i) row[{idx[4 * i], idx[4 * i + 1], idx[4 * i + 2], idx[4 * i + 3]}] = i;
  Pairs p(kernel[0] * kernel[1] * kernel[2]);
  for (std::int32_t o = 0; o < m; ++o) {
    int k = 0;
    for (int a = 0; a < kernel[0]; ++a)
      for (int b = 0; b < kernel[1]; ++b)
        for (int c = 0; c < kernel[2]; ++c, ++k) {
          Site s{idx[4 * o], std::int32_t(idx[4 * o + 1] + a - kernel[0] / 2),
                 std::int32_t(idx[4 * o + 2] + b - kernel[1] / 2), std::int32_t(idx[4 * o + 3] + c - kernel[2] / 2)};
          auto it = row.find(s);
          if (it != row.end()) p[k].push_back({it->second, o});
        }
  }
  return p;
}

// Reference strided conv: every dense output cell, every offset, looked up;
// output sites are the reached cells in lexicographic order.
void reference_strided(const std::vector<std::int32_t>& idx, std::int64_t batch, const Dims3& shape,
                       const Dims3& kernel, const Dims3& stride, const Dims3& pad, std::vector<Site>& out_sites,
                       Pairs& pairs) {
  std::map<Site, std::int32_t> row;
  const std::int32_t m = std::int32_t(idx.size() / 4);
  for (std::int32_t i = 0; i < m; ++i) row[{idx[4 * i], idx[4 * i + 1], idx[4 * i + 2], idx[4 * i + 3]}] = i;
  Dims3 os;
  for (int a = 0; a < 3; ++a) os[a] = (shape[a] + 2 * pad[a] - kernel[a]) / stride[a] + 1;
  std::vector<std::tuple<std::int32_t, std::int32_t, Site>> found;  // in row, offset, out site
  for (std::int32_t b = 0; b < batch; ++b)
    for (std::int32_t z = 0; z < os[0]; ++z)
      for (std::int32_t y = 0; y < os[1]; ++y)
        for (std::int32_t x = 0; x < os[2]; ++x) {
          int k = 0;
          for (int a = 0; a < kernel[0]; ++a)
            for (int c = 0; c < kernel[1]; ++c)
              for (int d = 0; d < kernel[2]; ++d, ++k) {
                Site in{b, std::int32_t(z * stride[0] - pad[0] + a), std::int32_t(y * stride[1] - pad[1] + c),
                        std::int32_t(x * stride[2] - pad[2] + d)};
                auto it = row.find(in);
                if (it != row.end()) found.emplace_back(it->second, k, Site{b, z, y, x});
              }
        }
  std::set<Site> reached;
  for (auto& f : found) reached.insert(std::get<2>(f));
  out_sites.assign(reached.begin(), reached.end());
  std::map<Site, std::int32_t> out_row;
  for (std::size_t j = 0; j < out_sites.size(); ++j) out_row[out_sites[j]] = std::int32_t(j);
  pairs.assign(kernel[0] * kernel[1] * kernel[2], {});
  for (auto& f : found) pairs[std::get<1>(f)].push_back({std::get<0>(f), out_row[std::get<2>(f)]});
  for (auto& p : pairs) std::sort(p.begin(), p.end());  // ordered by input row
}

void expect_subm(const std::vector<std::int32_t>& idx, std::int64_t batch, const Dims3& shape, const Dims3& kernel,
                 int threads) {
  rote::SparseSites sites{idx.data(), std::int64_t(idx.size() / 4), batch, shape};
  EXPECT_EQ(pairs_of(rote::submanifold_rules(sites, kernel, threads)), reference_subm(idx, kernel));
}

void expect_strided(const std::vector<std::int32_t>& idx, std::int64_t batch, const Dims3& shape, const Dims3& kernel,
                    const Dims3& stride, const Dims3& pad, int threads) {
  rote::SparseSites sites{idx.data(), std::int64_t(idx.size() / 4), batch, shape};
  const rote::StridedRules r = rote::strided_rules(sites, kernel, stride, pad, threads);
  std::vector<Site> ref_sites;
  Pairs ref_pairs;
  reference_strided(idx, batch, shape, kernel, stride, pad, ref_sites, ref_pairs);
  ASSERT_EQ(r.num_out, std::int64_t(ref_sites.size()));
  for (std::int64_t j = 0; j < r.num_out; ++j) {
    const Site got{r.out_indices[4 * j], r.out_indices[4 * j + 1], r.out_indices[4 * j + 2], r.out_indices[4 * j + 3]};
    ASSERT_EQ(got, ref_sites[j]) << "output site " << j;
  }
  EXPECT_EQ(pairs_of(r.rules), ref_pairs);
  for (int a = 0; a < 3; ++a) EXPECT_EQ(r.out_shape[a], (shape[a] + 2 * pad[a] - kernel[a]) / stride[a] + 1);
}

TEST(SparseRules, SubmanifoldRandom) {
  std::mt19937 rng(1);
  const Dims3 shape{7, 9, 11};
  for (int threads : {1, 2}) {
    for (Dims3 kernel : {Dims3{3, 3, 3}, Dims3{1, 3, 5}, Dims3{1, 1, 1}}) {
      expect_subm(random_sites(150, 2, shape, rng), 2, shape, kernel, threads);
    }
  }
}

TEST(SparseRules, SubmanifoldThreadedPath) {
  // Enough work (sites x offsets) for the parallel loops to run.
  std::mt19937 rng(2);
  const Dims3 shape{20, 40, 40};
  const auto idx = random_sites(6000, 3, shape, rng);
  expect_subm(idx, 3, shape, {3, 3, 3}, 2);
  expect_strided(idx, 3, shape, {3, 3, 3}, {2, 2, 2}, {1, 1, 1}, 2);
}

TEST(SparseRules, StridedRandom) {
  std::mt19937 rng(3);
  const Dims3 shape{6, 9, 10};
  const std::vector<std::tuple<Dims3, Dims3, Dims3>> configs = {{{3, 3, 3}, {2, 2, 2}, {1, 1, 1}},
                                                                {{2, 2, 2}, {2, 2, 2}, {0, 0, 0}},
                                                                {{3, 1, 1}, {2, 1, 1}, {0, 0, 0}},
                                                                {{3, 3, 3}, {1, 1, 1}, {0, 0, 0}},
                                                                {{3, 3, 3}, {3, 2, 1}, {2, 0, 1}}};
  for (int threads : {1, 2}) {
    for (const auto& [k, s, p] : configs) expect_strided(random_sites(120, 2, shape, rng), 2, shape, k, s, p, threads);
  }
}

TEST(SparseRules, BordersSingleAndEmpty) {
  const Dims3 shape{4, 5, 6};
  // Every corner of the grid in two batches.
  std::vector<std::int32_t> corners;
  for (int b = 0; b < 2; ++b)
    for (int z : {0, 3})
      for (int y : {0, 4})
        for (int x : {0, 5}) corners.insert(corners.end(), {b, z, y, x});
  expect_subm(corners, 2, shape, {3, 3, 3}, 1);
  expect_strided(corners, 2, shape, {3, 3, 3}, {2, 2, 2}, {1, 1, 1}, 1);
  expect_strided(corners, 2, shape, {3, 3, 3}, {1, 1, 1}, {2, 2, 2}, 1);

  const std::vector<std::int32_t> single{0, 2, 2, 2};
  expect_subm(single, 1, shape, {3, 3, 3}, 1);
  expect_strided(single, 1, shape, {3, 3, 3}, {2, 2, 2}, {1, 1, 1}, 1);

  const std::vector<std::int32_t> none;
  rote::SparseSites empty{none.data(), 0, 1, shape};
  const rote::RuleBook sub = rote::submanifold_rules(empty, {3, 3, 3});
  EXPECT_EQ(sub.offsets, std::vector<std::int64_t>(28, 0));
  const rote::StridedRules st = rote::strided_rules(empty, {3, 3, 3}, {2, 2, 2}, {1, 1, 1});
  EXPECT_EQ(st.num_out, 0);
  EXPECT_TRUE(st.out_indices.empty());
}

TEST(SparseRules, RejectsBadInput) {
  const Dims3 shape{4, 4, 4};
  auto subm = [&](std::vector<std::int32_t> idx, std::int64_t batch, Dims3 kernel) {
    rote::SparseSites s{idx.data(), std::int64_t(idx.size() / 4), batch, shape};
    rote::submanifold_rules(s, kernel);
  };
  EXPECT_THROW(subm({0, 1, 1, 1, 0, 1, 1, 1}, 1, {3, 3, 3}), rote::InvalidArgument);  // duplicate
  EXPECT_THROW(subm({1, 1, 1, 1}, 1, {3, 3, 3}), rote::InvalidArgument);              // batch index
  EXPECT_THROW(subm({0, 4, 1, 1}, 1, {3, 3, 3}), rote::InvalidArgument);              // z outside
  EXPECT_THROW(subm({0, 1, -1, 1}, 1, {3, 3, 3}), rote::InvalidArgument);             // y negative
  EXPECT_THROW(subm({0, 1, 1, 1}, 1, {2, 3, 3}), rote::InvalidArgument);              // even kernel
  EXPECT_THROW(subm({0, 1, 1, 1}, 0, {3, 3, 3}), rote::InvalidArgument);              // batch size
  std::vector<std::int32_t> one{0, 1, 1, 1};
  rote::SparseSites s{one.data(), 1, 1, shape};
  EXPECT_THROW(rote::strided_rules(s, {5, 3, 3}, {1, 1, 1}, {0, 0, 0}), rote::InvalidArgument);   // kernel > grid
  EXPECT_THROW(rote::strided_rules(s, {3, 3, 3}, {0, 1, 1}, {0, 0, 0}), rote::InvalidArgument);   // stride
  EXPECT_THROW(rote::strided_rules(s, {3, 3, 3}, {1, 1, 1}, {-1, 0, 0}), rote::InvalidArgument);  // padding
  rote::SparseSites huge{one.data(), 1, 1 << 30, {1 << 30, 1 << 30, 4}};
  EXPECT_THROW(rote::submanifold_rules(huge, {3, 3, 3}), rote::InvalidArgument);  // key overflow
}

// ------------------------------------------------------------ voxelization

struct RefVoxels {
  std::vector<std::array<std::int32_t, 3>> coords;
  std::vector<std::vector<std::int64_t>> rows;  // point rows per voxel
};

RefVoxels reference_voxelize(const std::vector<float>& pts, std::int64_t c, const rote::VoxelGridSpec& spec,
                             std::int64_t max_points, std::int64_t max_voxels) {
  std::int64_t shape[3];
  for (int a = 0; a < 3; ++a) shape[a] = std::llround((spec.range[a + 3] - spec.range[a]) / spec.voxel_size[a]);
  RefVoxels ref;
  std::map<std::array<std::int32_t, 3>, std::size_t> id;
  for (std::int64_t i = 0; i < std::int64_t(pts.size()) / c; ++i) {
    std::int64_t v[3];
    bool inside = true;
    for (int a = 0; a < 3; ++a) {
      v[a] = std::int64_t(std::floor((double(pts[i * c + a]) - spec.range[a]) / spec.voxel_size[a]));
      inside = inside && v[a] >= 0 && v[a] < shape[a];
    }
    if (!inside) continue;
    const std::array<std::int32_t, 3> zyx{std::int32_t(v[2]), std::int32_t(v[1]), std::int32_t(v[0])};
    auto it = id.find(zyx);
    if (it == id.end()) {
      if (std::int64_t(ref.coords.size()) >= max_voxels) continue;
      it = id.emplace(zyx, ref.coords.size()).first;
      ref.coords.push_back(zyx);
      ref.rows.emplace_back();
    }
    if (std::int64_t(ref.rows[it->second].size()) < max_points) ref.rows[it->second].push_back(i);
  }
  return ref;
}

void expect_voxels(const std::vector<float>& pts, std::int64_t c, const rote::VoxelGridSpec& spec,
                   std::int64_t max_points, std::int64_t max_voxels, int threads) {
  const rote::PointView view{pts.data(), std::int64_t(pts.size()) / c, c};
  const rote::Voxels v = rote::voxelize(view, spec, max_points, max_voxels, threads);
  const RefVoxels ref = reference_voxelize(pts, c, spec, max_points, max_voxels);
  ASSERT_EQ(v.num_voxels, std::int64_t(ref.coords.size()));
  for (std::int64_t j = 0; j < v.num_voxels; ++j) {
    for (int a = 0; a < 3; ++a) ASSERT_EQ(v.coords[3 * j + a], ref.coords[j][a]);
    ASSERT_EQ(v.num_points[j], std::int32_t(ref.rows[j].size()));
    for (std::int64_t s = 0; s < max_points; ++s) {
      for (std::int64_t ch = 0; ch < c; ++ch) {
        const float want = s < std::int64_t(ref.rows[j].size()) ? pts[ref.rows[j][s] * c + ch] : 0.0f;
        ASSERT_EQ(v.features[(j * max_points + s) * c + ch], want);
      }
    }
  }
  const std::vector<float> mean =
      rote::mean_voxel_features(v.features.data(), v.num_points.data(), v.num_voxels, max_points, c, threads);
  for (std::int64_t j = 0; j < v.num_voxels; ++j) {
    for (std::int64_t ch = 0; ch < c; ++ch) {
      double sum = 0;
      for (std::int64_t r : ref.rows[j]) sum += pts[r * c + ch];
      ASSERT_FLOAT_EQ(mean[j * c + ch], float(sum / double(ref.rows[j].size())));
    }
  }
}

TEST(Voxelize, RandomAgainstReference) {
  std::mt19937 rng(5);
  const rote::VoxelGridSpec spec{{0.4, 0.5, 0.25}, {-2.0, -3.0, -1.0, 2.0, 3.0, 1.0}};
  for (int threads : {1, 2}) {
    for (std::int64_t n : {0, 1, 50, 30000}) {  // 30000 points: the threaded path
      std::uniform_real_distribution<float> u(-2.5f, 2.5f);
      std::vector<float> pts(4 * n);
      for (float& x : pts) x = u(rng);
      expect_voxels(pts, 4, spec, 5, 1 << 20, threads);
      expect_voxels(pts, 4, spec, 1, 40, threads);  // max voxels and max points bind
    }
  }
}

TEST(Voxelize, BoundariesAndDuplicates) {
  const rote::VoxelGridSpec spec{{0.5, 0.5, 0.5}, {0.0, 0.0, 0.0, 2.0, 2.0, 2.0}};
  std::vector<float> pts;
  // Points on voxel faces, on the lower corner, on the upper range face
  // (outside: floor gives the grid size) and just below it.
  for (float x : {0.0f, 0.5f, 1.0f, 1.5f, 2.0f, 1.9999999f, -1e-7f}) pts.insert(pts.end(), {x, 0.5f, 1.0f});
  for (int i = 0; i < 10; ++i) pts.insert(pts.end(), {0.25f, 0.25f, 0.25f});  // one crowded voxel
  expect_voxels(pts, 3, spec, 4, 100, 1);
  expect_voxels(pts, 3, spec, 32, 3, 1);
}

TEST(Voxelize, RejectsBadInput) {
  std::vector<float> pts{0.1f, 0.1f, 0.1f, std::nanf(""), 0.0f, 0.0f};
  const rote::PointView view{pts.data(), 2, 3};
  const rote::VoxelGridSpec ok{{0.5, 0.5, 0.5}, {0, 0, 0, 1, 1, 1}};
  EXPECT_THROW(rote::voxelize(view, ok, 4, 10), rote::InvalidArgument);  // NaN
  const rote::PointView first{pts.data(), 1, 3};
  EXPECT_NO_THROW(rote::voxelize(first, ok, 4, 10));
  EXPECT_THROW(rote::voxelize(first, ok, 0, 10), rote::InvalidArgument);
  EXPECT_THROW(rote::voxelize(first, ok, 4, 0), rote::InvalidArgument);
  EXPECT_THROW(rote::voxelize(first, {{0.0, 0.5, 0.5}, {0, 0, 0, 1, 1, 1}}, 4, 10), rote::InvalidArgument);
  EXPECT_THROW(rote::voxelize(first, {{0.5, 0.5, 0.5}, {0, 0, 1, 1, 1, 0}}, 4, 10), rote::InvalidArgument);
  EXPECT_THROW(rote::voxelize(first, {{1.0, 1.0, 1.0}, {0, 0, 0, 0.4, 1, 1}}, 4, 10), rote::InvalidArgument);
  EXPECT_THROW(rote::voxelize(first, {{1e-7, 1.0, 1.0}, {0, 0, 0, 1, 1, 1}}, 4, 10), rote::InvalidArgument);
  std::vector<std::int32_t> bad_count{5};
  std::vector<float> feats(4 * 3, 0.0f);
  EXPECT_THROW(rote::mean_voxel_features(feats.data(), bad_count.data(), 1, 4, 3), rote::InvalidArgument);
}

}  // namespace
