#include "binding_utils.hpp"
#include "rote/band_count.hpp"
#include "rote/kdtree.hpp"
#include "rote/radius_grid.hpp"

namespace rote::bindings {

namespace {
py::tuple lists_to_numpy(NeighborLists&& lists) {
  return py::make_tuple(to_numpy(std::move(lists.offsets)), to_numpy(std::move(lists.indices)));
}
}  // namespace

void bind_neighbors(py::module_& m) {
  m.def("band_count_kernel", &band_count_kernel_name);
  m.def("set_band_count_kernel", [](const std::string& name) { set_band_count_kernel(name.c_str()); }, py::arg("name"));
  py::class_<RadiusGrid>(m, "RadiusGrid")
      .def(py::init([](const FloatArray& points, double radius, bool keep_indices, int num_threads) {
             const PointView view = point_view(points, "points");
             py::gil_scoped_release release;
             return new RadiusGrid(view, radius, keep_indices, num_threads);
           }),
           py::arg("points"), py::arg("radius"), py::arg("keep_indices") = true, py::arg("num_threads") = 0)
      .def_property_readonly("radius", &RadiusGrid::radius)
      .def_property_readonly("size", &RadiusGrid::size)
      .def_property_readonly("memory_bytes", &RadiusGrid::memory_bytes)
      .def(
          "count",
          [](const RadiusGrid& g, const FloatArray& queries, int num_threads) {
            const PointView q = point_view(queries, "queries");
            Int32Array out(q.n);
            std::int32_t* dst = out.mutable_data();
            py::gil_scoped_release release;
            g.count(q, dst, num_threads);
            return out;
          },
          py::arg("queries"), py::arg("num_threads") = 0)
      .def(
          "search",
          [](const RadiusGrid& g, const FloatArray& queries, int num_threads) {
            const PointView q = point_view(queries, "queries");
            NeighborLists lists;
            {
              py::gil_scoped_release release;
              lists = g.search(q, num_threads);
            }
            return lists_to_numpy(std::move(lists));
          },
          py::arg("queries"), py::arg("num_threads") = 0);

  py::class_<KDTree>(m, "KDTree")
      .def(py::init([](const FloatArray& points, int leaf_size, int num_threads) {
             const PointView view = point_view(points, "points");
             py::gil_scoped_release release;
             return new KDTree(view, leaf_size, num_threads);
           }),
           py::arg("points"), py::arg("leaf_size") = 16, py::arg("num_threads") = 0)
      .def_property_readonly("size", &KDTree::size)
      .def_property_readonly("memory_bytes", &KDTree::memory_bytes)
      .def(
          "count_radius",
          [](const KDTree& t, const FloatArray& queries, const DoubleArray& radii, int num_threads) {
            const PointView q = point_view(queries, "queries");
            if (radii.ndim() != 1 || (radii.shape(0) != 1 && radii.shape(0) != q.n)) {
              throw InvalidArgument("radii must hold one radius or one per query");
            }
            Int32Array out(q.n);
            std::int32_t* dst = out.mutable_data();
            const double* r = radii.data();
            const bool per_query = radii.shape(0) == q.n && q.n != 1;
            py::gil_scoped_release release;
            t.count_radius(q, r, per_query, dst, num_threads);
            return out;
          },
          py::arg("queries"), py::arg("radii"), py::arg("num_threads") = 0)
      .def(
          "search_radius",
          [](const KDTree& t, const FloatArray& queries, const DoubleArray& radii, int num_threads) {
            const PointView q = point_view(queries, "queries");
            if (radii.ndim() != 1 || (radii.shape(0) != 1 && radii.shape(0) != q.n)) {
              throw InvalidArgument("radii must hold one radius or one per query");
            }
            const double* r = radii.data();
            const bool per_query = radii.shape(0) == q.n && q.n != 1;
            NeighborLists lists;
            {
              py::gil_scoped_release release;
              lists = t.search_radius(q, r, per_query, num_threads);
            }
            return lists_to_numpy(std::move(lists));
          },
          py::arg("queries"), py::arg("radii"), py::arg("num_threads") = 0)
      .def(
          "knn",
          [](const KDTree& t, const FloatArray& queries, int k, int num_threads) {
            const PointView q = point_view(queries, "queries");
            if (k < 1) throw InvalidArgument("k must be at least 1, got " + std::to_string(k));
            Int64Array idx({static_cast<py::ssize_t>(q.n), static_cast<py::ssize_t>(k)});
            DoubleArray dist({static_cast<py::ssize_t>(q.n), static_cast<py::ssize_t>(k)});
            std::int64_t* pi = idx.mutable_data();
            double* pd = dist.mutable_data();
            {
              py::gil_scoped_release release;
              t.knn(q, k, pi, pd, num_threads);
            }
            return py::make_tuple(idx, dist);
          },
          py::arg("queries"), py::arg("k"), py::arg("num_threads") = 0);
}

}  // namespace rote::bindings
