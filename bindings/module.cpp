// rote._core: the pybind11 module. Each component binds itself from its own
// file (bind_*.cpp); this file only lists them. No logic lives here.
#include "binding_utils.hpp"

namespace rote::bindings {
void bind_neighbors(py::module_& m);
void bind_ppscore(py::module_& m);
void bind_boxes(py::module_& m);
void bind_eval(py::module_& m);
void bind_point_ops(py::module_& m);
void bind_sparse(py::module_& m);
}  // namespace rote::bindings

PYBIND11_MODULE(_core, m) {
  m.doc() = "rote C++ core (OpenMP): neighbour search, PP-scores, aggregation, box geometry";
  rote::bindings::register_exceptions(m);
  rote::bindings::bind_neighbors(m);
  rote::bindings::bind_ppscore(m);
  rote::bindings::bind_boxes(m);
  rote::bindings::bind_eval(m);
  rote::bindings::bind_point_ops(m);
  rote::bindings::bind_sparse(m);
}
