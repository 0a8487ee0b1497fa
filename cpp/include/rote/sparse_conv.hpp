// Rule books of sparse 3D convolutions (submanifold, strided and, by
// transposition, inverse), the index part of spconv-style sparse convolution.
//
// Active sites are int32 rows (b, z, y, x) of an (m, 4) array on a grid of
// `batch_size` x (dz, dy, dx) cells; they must be in range and distinct. A
// kernel of size (kz, ky, kx) has kz * ky * kx offsets numbered
// k = (iz * ky + iy) * kx + ix. A rule book lists, per offset k, the pairs
// (in_row, out_row) such that out[out_row] += in[in_row] @ W[k]:
// in_rows[offsets[k] .. offsets[k + 1]) and out_rows[...] alike.
//
// * Submanifold (stride 1, padding k / 2 per axis, odd kernel): the output
//   sites are the input sites; input site i feeds output o at offset
//   (iz, iy, ix) if i = o + (iz - kz / 2, iy - ky / 2, ix - kx / 2).
// * Strided: input i feeds output o at offset (iz, ...) if
//   i = o * stride - padding + offset on every axis, exactly as dense
//   conv3d; the output sites are every output cell reached by some input, in
//   increasing (b, z, y, x) order.
// * Inverse (transposed) convolution of a strided rule book swaps in_rows and
//   out_rows with the same offsets: that is dense conv_transpose3d restricted
//   to the strided layer's input sites.
//
// Within an offset, pairs are ordered by output row (submanifold) or input
// row (strided). Everything is deterministic.
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "rote/common.hpp"

namespace rote {

using Dims3 = std::array<std::int64_t, 3>;  // z, y, x

struct SparseSites {
  const std::int32_t* indices = nullptr;  // (m, 4): b, z, y, x
  std::int64_t m = 0;
  std::int64_t batch_size = 1;
  Dims3 shape{1, 1, 1};
};

struct RuleBook {
  std::int64_t kernel_volume = 0;
  std::vector<std::int64_t> offsets;  // kernel_volume + 1
  std::vector<std::int32_t> in_rows;
  std::vector<std::int32_t> out_rows;
};

struct StridedRules {
  RuleBook rules;
  Dims3 out_shape{0, 0, 0};
  std::int64_t num_out = 0;
  std::vector<std::int32_t> out_indices;  // (num_out, 4): b, z, y, x
};

// Output grid of a strided conv: (d + 2 p - k) / s + 1 per axis. Throws
// InvalidArgument if k < 1, s < 1, p < 0 or the output would be empty.
Dims3 conv_output_shape(const Dims3& shape, const Dims3& kernel, const Dims3& stride, const Dims3& padding);

// Throws InvalidArgument on bad sites (out of range, duplicates), an even
// kernel or a kernel with more than 2^12 offsets.
RuleBook submanifold_rules(const SparseSites& sites, const Dims3& kernel, int num_threads = 0);

StridedRules strided_rules(const SparseSites& sites, const Dims3& kernel, const Dims3& stride, const Dims3& padding,
                           int num_threads = 0);

}  // namespace rote
