// Voxelization and sparse-convolution rule books (rote.sparse).
#include "binding_utils.hpp"
#include "rote/sparse_conv.hpp"
#include "rote/voxelize.hpp"

namespace rote::bindings {

namespace {

py::ssize_t dim(std::int64_t v) { return static_cast<py::ssize_t>(v); }

SparseSites sites_of(const Int32Array& indices, std::int64_t batch_size, const Dims3& shape) {
  if (indices.ndim() != 2 || indices.shape(1) != 4) {
    throw InvalidArgument("indices must have shape (M, 4): batch, z, y, x");
  }
  return SparseSites{indices.data(), static_cast<std::int64_t>(indices.shape(0)), batch_size, shape};
}

py::tuple rule_arrays(RuleBook&& book) {
  return py::make_tuple(to_numpy(std::move(book.offsets)), to_numpy(std::move(book.in_rows)),
                        to_numpy(std::move(book.out_rows)));
}

}  // namespace

void bind_sparse(py::module_& m) {
  m.def(
      "voxelize",
      [](const FloatArray& points, std::array<double, 3> voxel_size, std::array<double, 6> point_range,
         std::int64_t max_points, std::int64_t max_voxels, int num_threads) {
        const PointView view = point_view(points, "points");
        Voxels v;
        {
          py::gil_scoped_release release;
          v = voxelize(view, VoxelGridSpec{voxel_size, point_range}, max_points, max_voxels, num_threads);
        }
        auto features =
            to_numpy(std::move(v.features)).reshape({dim(v.num_voxels), dim(v.max_points), dim(v.channels)});
        auto coords = to_numpy(std::move(v.coords)).reshape({dim(v.num_voxels), dim(3)});
        return py::make_tuple(features, coords, to_numpy(std::move(v.num_points)));
      },
      py::arg("points"), py::arg("voxel_size"), py::arg("point_range"), py::arg("max_points"), py::arg("max_voxels"),
      py::arg("num_threads") = 0);

  m.def(
      "voxel_grid_shape",
      [](std::array<double, 3> voxel_size, std::array<double, 6> point_range) {
        return voxel_grid_shape(VoxelGridSpec{voxel_size, point_range});
      },
      py::arg("voxel_size"), py::arg("point_range"));

  m.def(
      "mean_voxel_features",
      [](const FloatArray& features, const Int32Array& num_points, int num_threads) {
        if (features.ndim() != 3) throw InvalidArgument("features must have shape (M, max_points, C)");
        if (num_points.ndim() != 1 || num_points.shape(0) != features.shape(0)) {
          throw InvalidArgument("num_points must have shape (M,) matching features");
        }
        const std::int64_t mv = features.shape(0), p = features.shape(1), c = features.shape(2);
        std::vector<float> mean;
        {
          py::gil_scoped_release release;
          mean = mean_voxel_features(features.data(), num_points.data(), mv, p, c, num_threads);
        }
        return to_numpy(std::move(mean)).reshape({dim(mv), dim(c)});
      },
      py::arg("features"), py::arg("num_points"), py::arg("num_threads") = 0);

  m.def(
      "sparse_submanifold_rules",
      [](const Int32Array& indices, std::int64_t batch_size, Dims3 spatial_shape, Dims3 kernel, int num_threads) {
        const SparseSites sites = sites_of(indices, batch_size, spatial_shape);
        RuleBook book;
        {
          py::gil_scoped_release release;
          book = submanifold_rules(sites, kernel, num_threads);
        }
        return rule_arrays(std::move(book));
      },
      py::arg("indices"), py::arg("batch_size"), py::arg("spatial_shape"), py::arg("kernel"),
      py::arg("num_threads") = 0);

  m.def(
      "sparse_strided_rules",
      [](const Int32Array& indices, std::int64_t batch_size, Dims3 spatial_shape, Dims3 kernel, Dims3 stride,
         Dims3 padding, int num_threads) {
        const SparseSites sites = sites_of(indices, batch_size, spatial_shape);
        StridedRules r;
        {
          py::gil_scoped_release release;
          r = strided_rules(sites, kernel, stride, padding, num_threads);
        }
        auto out_indices = to_numpy(std::move(r.out_indices)).reshape({dim(r.num_out), dim(4)});
        return py::make_tuple(out_indices, r.out_shape, rule_arrays(std::move(r.rules)));
      },
      py::arg("indices"), py::arg("batch_size"), py::arg("spatial_shape"), py::arg("kernel"), py::arg("stride"),
      py::arg("padding"), py::arg("num_threads") = 0);
}

}  // namespace rote::bindings
