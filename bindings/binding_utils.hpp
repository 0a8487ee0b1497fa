// Helpers shared by the bind_*.cpp files: array checks and conversions.
// Python-side validation (rote/_validate.py) gives the user-facing messages;
// these checks are the last line of defence and also raise ValueError.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <string>

#include "rote/common.hpp"

namespace py = pybind11;

namespace rote::bindings {

using FloatArray = py::array_t<float, py::array::c_style | py::array::forcecast>;
using DoubleArray = py::array_t<double, py::array::c_style | py::array::forcecast>;
using Int32Array = py::array_t<std::int32_t, py::array::c_style | py::array::forcecast>;
using Int64Array = py::array_t<std::int64_t, py::array::c_style | py::array::forcecast>;

inline void register_exceptions(py::module_& m) {
  (void)m;
  py::register_exception_translator([](std::exception_ptr p) {
    try {
      if (p) std::rethrow_exception(p);
    } catch (const rote::InvalidArgument& e) {
      PyErr_SetString(PyExc_ValueError, e.what());
    }
  });
}

// A view of a C-contiguous float32 (n, k>=3) array.
inline PointView point_view(const FloatArray& a, const char* what) {
  if (a.ndim() != 2 || a.shape(1) < 3) {
    throw rote::InvalidArgument(std::string(what) + " must have shape (N, 3+), got ndim " + std::to_string(a.ndim()));
  }
  return PointView{a.data(), static_cast<std::int64_t>(a.shape(0)), static_cast<std::int64_t>(a.shape(1))};
}

// Moves a std::vector into a 1-D numpy array without copying.
template <typename T>
py::array_t<T> to_numpy(std::vector<T>&& v) {
  auto* heap = new std::vector<T>(std::move(v));
  py::capsule owner(heap, [](void* p) { delete static_cast<std::vector<T>*>(p); });
  return py::array_t<T>({static_cast<py::ssize_t>(heap->size())}, {sizeof(T)}, heap->data(), owner);
}

}  // namespace rote::bindings
