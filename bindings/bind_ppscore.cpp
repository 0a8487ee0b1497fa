#include "binding_utils.hpp"
#include "rote/aggregate.hpp"
#include "rote/ppscore.hpp"

namespace rote::bindings {

namespace {
std::vector<PointView> views_of(const std::vector<FloatArray>& arrays, const char* what) {
  std::vector<PointView> views;
  views.reserve(arrays.size());
  for (const FloatArray& a : arrays) views.push_back(point_view(a, what));
  return views;
}

py::array_t<float> cloud_to_numpy(std::vector<float>&& cloud) {
  const py::ssize_t m = static_cast<py::ssize_t>(cloud.size() / 3);
  return to_numpy(std::move(cloud)).reshape({m, py::ssize_t(3)});
}
}  // namespace

void bind_ppscore(py::module_& m) {
  m.def("entropy_score", [](const Int32Array& counts) {
    if (counts.ndim() != 2) throw InvalidArgument("counts must be (N, T)");
    const int T = static_cast<int>(counts.shape(1));
    py::array_t<float> out(counts.shape(0));
    for (py::ssize_t i = 0; i < counts.shape(0); ++i) out.mutable_data()[i] = entropy_score(counts.data() + i * T, T);
    return out;
  });

  // The traversal arrays stay referenced by Python only while building; the
  // index keeps its own float32 copy.
  py::class_<TraversalIndex>(m, "TraversalIndex")
      .def(py::init([](const std::vector<FloatArray>& traversals, double radius, int num_threads) {
             const std::vector<PointView> views = views_of(traversals, "traversal");
             py::gil_scoped_release release;
             return new TraversalIndex(views, radius, num_threads);
           }),
           py::arg("traversals"), py::arg("radius"), py::arg("num_threads") = 0)
      .def_property_readonly("num_traversals", &TraversalIndex::num_traversals)
      .def_property_readonly("radius", &TraversalIndex::radius)
      .def_property_readonly("memory_bytes", &TraversalIndex::memory_bytes)
      .def_property_readonly("num_points", &TraversalIndex::num_points)
      .def(
          "counts",
          [](const TraversalIndex& index, const FloatArray& queries, int num_threads,
             std::optional<std::vector<int>> traversals) {
            const PointView q = point_view(queries, "points");
            py::array_t<std::int32_t> out(
                {static_cast<py::ssize_t>(q.n), static_cast<py::ssize_t>(index.num_traversals())});
            std::int32_t* dst = out.mutable_data();
            py::gil_scoped_release release;
            index.counts(q, dst, num_threads, traversals ? &*traversals : nullptr);
            return out;
          },
          py::arg("points"), py::arg("num_threads") = 0, py::arg("traversals") = py::none())
      .def(
          "ppscore",
          [](const TraversalIndex& index, const FloatArray& queries, int num_threads) {
            const PointView q = point_view(queries, "points");
            py::array_t<float> out(q.n);
            float* dst = out.mutable_data();
            py::gil_scoped_release release;
            index.ppscore(q, dst, num_threads);
            return out;
          },
          py::arg("points"), py::arg("num_threads") = 0);

  m.def(
      "aggregate_traversal",
      [](const std::vector<FloatArray>& frames, const DoubleArray& poses, const DoubleArray& reference_pose,
         double max_range, std::array<double, 2> ego_half, double voxel_size, int num_threads) {
        const std::vector<PointView> views = views_of(frames, "frame");
        if (poses.ndim() != 3 || poses.shape(0) != static_cast<py::ssize_t>(views.size()) || poses.shape(1) != 4 ||
            poses.shape(2) != 4) {
          throw InvalidArgument("poses must be (F, 4, 4), one per frame");
        }
        if (reference_pose.ndim() != 2 || reference_pose.shape(0) != 4 || reference_pose.shape(1) != 4) {
          throw InvalidArgument("reference_pose must be (4, 4)");
        }
        AggregateOptions options;
        options.max_range = max_range;
        options.ego_half = ego_half;
        options.voxel_size = voxel_size;
        std::vector<float> cloud;
        {
          py::gil_scoped_release release;
          cloud = aggregate_traversal(views, poses.data(), reference_pose.data(), options, num_threads);
        }
        return cloud_to_numpy(std::move(cloud));
      },
      py::arg("frames"), py::arg("poses"), py::arg("reference_pose"), py::arg("max_range") = 0.0,
      py::arg("ego_half") = std::array<double, 2>{0.0, 0.0}, py::arg("voxel_size") = 0.0, py::arg("num_threads") = 0);

  m.def(
      "voxel_downsample",
      [](const FloatArray& points, double voxel_size) {
        const PointView view = point_view(points, "points");
        std::vector<float> cloud;
        {
          py::gil_scoped_release release;
          cloud = voxel_downsample(view, voxel_size);
        }
        return cloud_to_numpy(std::move(cloud));
      },
      py::arg("points"), py::arg("voxel_size"));
}

}  // namespace rote::bindings
