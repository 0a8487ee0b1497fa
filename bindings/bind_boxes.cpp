#include "binding_utils.hpp"
#include "rote/boxes.hpp"

namespace rote::bindings {

namespace {
// Rows of a (n, cols) float64 array; the Python layer has validated values.
std::int64_t rows_of(const DoubleArray& a, py::ssize_t cols, const char* what) {
  if (a.ndim() != 2 || a.shape(1) != cols) {
    throw InvalidArgument(std::string(what) + " must have shape (N, " + std::to_string(cols) + ")");
  }
  return static_cast<std::int64_t>(a.shape(0));
}
}  // namespace

void bind_boxes(py::module_& m) {
  m.def(
      "rotated_iou_2d",
      [](const DoubleArray& a, const DoubleArray& b, int num_threads) {
        const std::int64_t na = rows_of(a, 5, "a"), nb = rows_of(b, 5, "b");
        check_boxes(a.data(), na, 5, 2, 2, "a");
        check_boxes(b.data(), nb, 5, 2, 2, "b");
        py::array_t<double> out({static_cast<py::ssize_t>(na), static_cast<py::ssize_t>(nb)});
        double* dst = out.mutable_data();
        py::gil_scoped_release release;
        rect_iou_matrix(a.data(), na, b.data(), nb, dst, num_threads);
        return out;
      },
      py::arg("a"), py::arg("b"), py::arg("num_threads") = 0);

  m.def(
      "box_iou",
      [](const DoubleArray& a, const DoubleArray& b, bool three_d, int num_threads) {
        const std::int64_t na = rows_of(a, 7, "a"), nb = rows_of(b, 7, "b");
        check_boxes(a.data(), na, 7, 3, 3, "a");
        check_boxes(b.data(), nb, 7, 3, 3, "b");
        py::array_t<double> out({static_cast<py::ssize_t>(na), static_cast<py::ssize_t>(nb)});
        double* dst = out.mutable_data();
        py::gil_scoped_release release;
        box_iou_matrix(a.data(), na, b.data(), nb, three_d, dst, num_threads);
        return out;
      },
      py::arg("a"), py::arg("b"), py::arg("three_d"), py::arg("num_threads") = 0);

  m.def(
      "points_in_boxes",
      [](const FloatArray& points, const DoubleArray& boxes, int num_threads) {
        const PointView view = point_view(points, "points");
        const std::int64_t nb = rows_of(boxes, 7, "boxes");
        check_boxes(boxes.data(), nb, 7, 3, 3, "boxes");
        std::vector<std::int32_t> out;
        {
          py::gil_scoped_release release;
          out = points_in_boxes(view, boxes.data(), nb, num_threads);
        }
        return to_numpy(std::move(out));
      },
      py::arg("points"), py::arg("boxes"), py::arg("num_threads") = 0);

  m.def(
      "box_point_indices",
      [](const FloatArray& points, const DoubleArray& boxes, int num_threads) {
        const PointView view = point_view(points, "points");
        const std::int64_t nb = rows_of(boxes, 7, "boxes");
        check_boxes(boxes.data(), nb, 7, 3, 3, "boxes");
        NeighborLists lists;
        {
          py::gil_scoped_release release;
          lists = box_point_indices(view, boxes.data(), nb, num_threads);
        }
        return py::make_tuple(to_numpy(std::move(lists.offsets)), to_numpy(std::move(lists.indices)));
      },
      py::arg("points"), py::arg("boxes"), py::arg("num_threads") = 0);

  m.def(
      "nms",
      [](const DoubleArray& boxes, const DoubleArray& scores, double iou_threshold, bool three_d, int num_threads,
         std::int64_t max_keep) {
        const std::int64_t n = rows_of(boxes, 7, "boxes");
        if (scores.ndim() != 1 || scores.shape(0) != n) throw InvalidArgument("scores must have shape (N,)");
        check_boxes(boxes.data(), n, 7, 3, 3, "boxes");
        check_boxes(scores.data(), n, 1, 0, 0, "scores");
        std::vector<std::int64_t> keep;
        {
          py::gil_scoped_release release;
          keep = nms(boxes.data(), n, scores.data(), iou_threshold, three_d, num_threads, max_keep);
        }
        return to_numpy(std::move(keep));
      },
      py::arg("boxes"), py::arg("scores"), py::arg("iou_threshold"), py::arg("three_d"), py::arg("num_threads") = 0,
      py::arg("max_keep") = -1);
}

}  // namespace rote::bindings
