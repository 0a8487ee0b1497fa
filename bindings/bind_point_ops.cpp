#include "binding_utils.hpp"
#include "rote/point_ops.hpp"

namespace rote::bindings {

namespace {
using BoolArray = py::array_t<bool, py::array::c_style>;

// (batch, n, 3) of a C-contiguous float32 cloud array (the core checks the values).
void cloud_shape(const FloatArray& a, const char* what, std::int64_t& batch, std::int64_t& n) {
  if (a.ndim() != 3 || a.shape(2) != 3) {
    throw InvalidArgument(std::string(what) + " must have shape (B, N, 3)");
  }
  batch = a.shape(0);
  n = a.shape(1);
}

void same_batch(std::int64_t a, std::int64_t b, const char* what) {
  if (a != b) {
    throw InvalidArgument(std::string(what) + ": batch sizes differ (" + std::to_string(a) + " vs " +
                          std::to_string(b) + ")");
  }
}

py::ssize_t dim(std::int64_t v) { return static_cast<py::ssize_t>(v); }

// uint8 buffer viewed as a numpy bool array (both one byte).
std::uint8_t* bool_data(BoolArray& a) { return reinterpret_cast<std::uint8_t*>(a.mutable_data()); }
}  // namespace

void bind_point_ops(py::module_& m) {
  m.def(
      "furthest_point_sample",
      [](const FloatArray& xyz, std::int64_t npoint, int num_threads) {
        std::int64_t batch, n;
        cloud_shape(xyz, "xyz", batch, n);
        if (npoint < 1 || npoint > n) throw InvalidArgument("npoint must be in [1, N]");
        Int64Array out({dim(batch), dim(npoint)});
        std::int64_t* dst = out.mutable_data();
        py::gil_scoped_release release;
        furthest_point_sample(xyz.data(), batch, n, npoint, dst, num_threads);
        return out;
      },
      py::arg("xyz"), py::arg("npoint"), py::arg("num_threads") = 0);

  m.def(
      "ball_query",
      [](const FloatArray& xyz, const FloatArray& new_xyz, double radius, std::int64_t nsample, int num_threads) {
        std::int64_t batch, n, batch_q, q;
        cloud_shape(xyz, "xyz", batch, n);
        cloud_shape(new_xyz, "new_xyz", batch_q, q);
        same_batch(batch, batch_q, "ball_query");
        if (nsample < 1) throw InvalidArgument("nsample must be at least 1");
        Int64Array idx({dim(batch), dim(q), dim(nsample)});
        BoolArray found({dim(batch), dim(q)});
        std::int64_t* pi = idx.mutable_data();
        std::uint8_t* pf = bool_data(found);
        {
          py::gil_scoped_release release;
          ball_query(xyz.data(), batch, n, new_xyz.data(), q, radius, nsample, pi, pf, num_threads);
        }
        return py::make_tuple(idx, found);
      },
      py::arg("xyz"), py::arg("new_xyz"), py::arg("radius"), py::arg("nsample"), py::arg("num_threads") = 0);

  m.def(
      "three_nn",
      [](const FloatArray& unknown, const FloatArray& known, int num_threads) {
        std::int64_t batch, n, batch_k, k;
        cloud_shape(unknown, "unknown", batch, n);
        cloud_shape(known, "known", batch_k, k);
        same_batch(batch, batch_k, "three_nn");
        py::array_t<float> dist({dim(batch), dim(n), dim(3)});
        Int64Array idx({dim(batch), dim(n), dim(3)});
        float* pd = dist.mutable_data();
        std::int64_t* pi = idx.mutable_data();
        {
          py::gil_scoped_release release;
          three_nn(unknown.data(), batch, n, known.data(), k, pd, pi, num_threads);
        }
        return py::make_tuple(dist, idx);
      },
      py::arg("unknown"), py::arg("known"), py::arg("num_threads") = 0);

  m.def(
      "roi_pool_indices",
      [](const FloatArray& points, const DoubleArray& boxes, std::int64_t num_sampled, double enlarge, bool random,
         std::uint64_t seed, int num_threads) {
        std::int64_t batch, n;
        cloud_shape(points, "points", batch, n);
        if (boxes.ndim() != 3 || boxes.shape(2) != 7) throw InvalidArgument("boxes must have shape (B, K, 7)");
        same_batch(batch, boxes.shape(0), "roi_pool_indices");
        const std::int64_t k = boxes.shape(1);
        if (num_sampled < 1) throw InvalidArgument("num_sampled must be at least 1");
        Int64Array idx({dim(batch), dim(k), dim(num_sampled)});
        BoolArray empty({dim(batch), dim(k)});
        std::int64_t* pi = idx.mutable_data();
        std::uint8_t* pe = bool_data(empty);
        {
          py::gil_scoped_release release;
          roi_pool_indices(points.data(), batch, n, boxes.data(), k, num_sampled, enlarge, random, seed, pi, pe,
                           num_threads);
        }
        return py::make_tuple(idx, empty);
      },
      py::arg("points"), py::arg("boxes"), py::arg("num_sampled"), py::arg("enlarge"), py::arg("random"),
      py::arg("seed"), py::arg("num_threads") = 0);
}

}  // namespace rote::bindings
