#include <optional>

#include "binding_utils.hpp"
#include "rote/kitti_eval.hpp"

namespace rote::bindings {

namespace {
using Int8Array = py::array_t<std::int8_t, py::array::c_style | py::array::forcecast>;
using UInt8Array = py::array_t<std::uint8_t, py::array::c_style | py::array::forcecast>;

eval::Layout layout_of(const Int64Array& gt_counts, const Int64Array& dt_counts) {
  if (gt_counts.ndim() != 1 || dt_counts.ndim() != 1 || gt_counts.shape(0) != dt_counts.shape(0)) {
    throw InvalidArgument("gt_counts and dt_counts must be 1-D with one entry per scan");
  }
  return eval::make_layout(gt_counts.data(), dt_counts.data(), gt_counts.shape(0));
}

void check_rows(const py::array& a, std::int64_t rows, py::ssize_t cols, const char* what) {
  const bool ok =
      cols == 0 ? (a.ndim() == 1 && a.shape(0) == rows) : (a.ndim() == 2 && a.shape(0) == rows && a.shape(1) == cols);
  if (!ok) {
    throw InvalidArgument(std::string(what) + " must have " + std::to_string(rows) + " rows" +
                          (cols ? " of " + std::to_string(cols) + " values" : std::string()));
  }
}

py::array_t<double> pair_array(const eval::Layout& l) { return py::array_t<double>(l.pair.back()); }
}  // namespace

void bind_eval(py::module_& m) {
  m.def(
      "eval_camera_box_overlaps",
      [](const DoubleArray& gt, const DoubleArray& dt, const Int64Array& gt_counts, const Int64Array& dt_counts,
         bool want_bev, bool want_3d, int num_threads) {
        const eval::Layout l = layout_of(gt_counts, dt_counts);
        check_rows(gt, l.gt.back(), 7, "gt boxes");
        check_rows(dt, l.dt.back(), 7, "dt boxes");
        py::object bev = py::none(), d3 = py::none();
        double *pb = nullptr, *p3 = nullptr;
        if (want_bev) {
          auto a = pair_array(l);
          pb = a.mutable_data();
          bev = a;
        }
        if (want_3d) {
          auto a = pair_array(l);
          p3 = a.mutable_data();
          d3 = a;
        }
        {
          py::gil_scoped_release release;
          eval::camera_box_overlaps(l, gt.data(), dt.data(), pb, p3, num_threads);
        }
        return py::make_tuple(bev, d3);
      },
      py::arg("gt"), py::arg("dt"), py::arg("gt_counts"), py::arg("dt_counts"), py::arg("bev") = true,
      py::arg("iou3d") = true, py::arg("num_threads") = 0);

  m.def(
      "eval_image_box_overlaps",
      [](const DoubleArray& gt, const DoubleArray& dt, const Int64Array& gt_counts, const Int64Array& dt_counts,
         int num_threads) {
        const eval::Layout l = layout_of(gt_counts, dt_counts);
        check_rows(gt, l.gt.back(), 4, "gt bbox");
        check_rows(dt, l.dt.back(), 4, "dt bbox");
        auto iou = pair_array(l), over = pair_array(l);
        double *pi = iou.mutable_data(), *po = over.mutable_data();
        {
          py::gil_scoped_release release;
          eval::image_box_overlaps(l, gt.data(), dt.data(), pi, po, num_threads);
        }
        return py::make_tuple(iou, over);
      },
      py::arg("gt"), py::arg("dt"), py::arg("gt_counts"), py::arg("dt_counts"), py::arg("num_threads") = 0);

  m.def(
      "eval_kitti_curve",
      [](const DoubleArray& overlaps, const Int64Array& gt_counts, const Int64Array& dt_counts,
         const Int8Array& gt_status, const Int8Array& dt_status, const DoubleArray& dt_score, double min_overlap,
         std::optional<DoubleArray> gt_alpha, std::optional<DoubleArray> dt_alpha,
         std::optional<DoubleArray> dontcare_overlaps, std::optional<UInt8Array> gt_is_dontcare, int num_sample_pts,
         int num_threads) {
        const eval::Layout l = layout_of(gt_counts, dt_counts);
        check_rows(overlaps, l.pair.back(), 0, "overlaps");
        check_rows(gt_status, l.gt.back(), 0, "gt_status");
        check_rows(dt_status, l.dt.back(), 0, "dt_status");
        check_rows(dt_score, l.dt.back(), 0, "dt_score");
        eval::CurveInput in;
        in.layout = &l;
        in.overlaps = overlaps.data();
        in.gt_status = gt_status.data();
        in.dt_status = dt_status.data();
        in.dt_score = dt_score.data();
        in.min_overlap = min_overlap;
        in.num_sample_pts = num_sample_pts;
        if (gt_alpha.has_value() != dt_alpha.has_value()) throw InvalidArgument("give both alphas or neither");
        if (gt_alpha) {
          check_rows(*gt_alpha, l.gt.back(), 0, "gt_alpha");
          check_rows(*dt_alpha, l.dt.back(), 0, "dt_alpha");
          in.gt_alpha = gt_alpha->data();
          in.dt_alpha = dt_alpha->data();
        }
        if (dontcare_overlaps.has_value() != gt_is_dontcare.has_value()) {
          throw InvalidArgument("give both dontcare_overlaps and gt_is_dontcare or neither");
        }
        if (dontcare_overlaps) {
          check_rows(*dontcare_overlaps, l.pair.back(), 0, "dontcare_overlaps");
          check_rows(*gt_is_dontcare, l.gt.back(), 0, "gt_is_dontcare");
          in.dontcare_overlaps = dontcare_overlaps->data();
          in.gt_is_dontcare = gt_is_dontcare->data();
        }
        eval::Curve c;
        {
          py::gil_scoped_release release;
          c = eval::compute_curve(in, num_threads);
        }
        py::dict out;
        out["num_valid_gt"] = c.num_valid_gt;
        out["thresholds"] = to_numpy(std::move(c.thresholds));
        out["tp"] = to_numpy(std::move(c.tp));
        out["fp"] = to_numpy(std::move(c.fp));
        out["fn"] = to_numpy(std::move(c.fn));
        out["similarity"] = to_numpy(std::move(c.similarity));
        return out;
      },
      py::arg("overlaps"), py::arg("gt_counts"), py::arg("dt_counts"), py::arg("gt_status"), py::arg("dt_status"),
      py::arg("dt_score"), py::arg("min_overlap"), py::arg("gt_alpha") = py::none(), py::arg("dt_alpha") = py::none(),
      py::arg("dontcare_overlaps") = py::none(), py::arg("gt_is_dontcare") = py::none(), py::arg("num_sample_pts") = 41,
      py::arg("num_threads") = 0);

  m.def(
      "eval_select_thresholds",
      [](const DoubleArray& scores, std::int64_t num_valid_gt, int num_sample_pts) {
        if (scores.ndim() != 1) throw InvalidArgument("scores must be 1-D");
        std::vector<double> s(scores.data(), scores.data() + scores.shape(0));
        return to_numpy(eval::select_thresholds(std::move(s), num_valid_gt, num_sample_pts));
      },
      py::arg("scores"), py::arg("num_valid_gt"), py::arg("num_sample_pts") = 41);

  m.def(
      "eval_distance_match",
      [](const DoubleArray& gt_xy, const DoubleArray& dt_xy, const Int64Array& gt_counts, const Int64Array& dt_counts,
         const DoubleArray& dt_score, double threshold, int num_threads) {
        const eval::Layout l = layout_of(gt_counts, dt_counts);
        check_rows(gt_xy, l.gt.back(), 2, "gt_xy");
        check_rows(dt_xy, l.dt.back(), 2, "dt_xy");
        check_rows(dt_score, l.dt.back(), 0, "dt_score");
        std::vector<std::uint8_t> matched;
        {
          py::gil_scoped_release release;
          matched = eval::distance_match(l, gt_xy.data(), dt_xy.data(), dt_score.data(), threshold, num_threads);
        }
        return to_numpy(std::move(matched));
      },
      py::arg("gt_xy"), py::arg("dt_xy"), py::arg("gt_counts"), py::arg("dt_counts"), py::arg("dt_score"),
      py::arg("threshold"), py::arg("num_threads") = 0);
}

}  // namespace rote::bindings
