// Shared checks and conversions of the collision ops (collision_ops_*.cpp). Every op of the
// collision layer takes CPU float64 tensors (int64 for indices) and reports malformed input as
// a TypeError (dtype) or ValueError (shape, NaN, range) in Python.
//
// The ops, by file:
//  collision_ops_projection.cpp  project, project_backward_qr, project_backward_kkt
//  collision_ops_ccd.cpp         ccd, time_of_impact, time_of_impact_backward
//  collision_ops_zones.cpp       impact_projection, impact_projection_backward, collide,
//                                collide_batch, collide_fields
//  collision_ops_stats.cpp       collision_stats, collision_stats_reset,
//                                collision_stats_configure, collision_stats_info,
//                                collision_compare_backwards
//  collision_ops_intersections.cpp  intersections
// Each file documents and registers its own ops (schema and CPU kernel); their autograd
// formulas are registered from Python (diffcloth/_collision_ops.py).
#pragma once

#include <torch/library.h>
#include <torch/torch.h>

#include <Eigen/Dense>
#include <Eigen/Sparse>
#include <optional>
#include <vector>

#include "core/collision/detection.h"
#include "core/collision/qp.h"

namespace diffcloth::ops {

// The CPU kernel of an op, for m.def(schema, cpu_kernel(&fn)) in a TORCH_LIBRARY_FRAGMENT.
template <class F>
torch::CppFunction cpu_kernel(F* f) {
  return torch::dispatch(c10::DispatchKey::CPU, f);
}

// dtype float64 on the CPU, else a TypeError / ValueError naming the input.
void check_f64(const at::Tensor& t, const char* name);
// No NaN or inf, else a ValueError.
void check_finite(const at::Tensor& t, const char* name);
// Whether t holds no NaN or inf (a loop over a contiguous float64 tensor's values, else
// at::isfinite).
bool all_finite(const at::Tensor& t);
// The least entry of a non-empty float64 tensor (a loop where contiguous, else at::min).
double min_value(const at::Tensor& t);

// The entries of t (any shape, float64) in row-major order, and back as a 1-D tensor.
Eigen::VectorXd to_vector(const at::Tensor& t);
at::Tensor to_tensor(const Eigen::VectorXd& v);

// A checked (n, 3) float64 tensor as positions, and back.
collision::Positions to_positions(const at::Tensor& t, const char* name);
at::Tensor positions_tensor(const collision::Positions& p);

// A checked (*, K) int64 tensor as an index matrix.
template <int K>
Eigen::Matrix<long, Eigen::Dynamic, K, Eigen::RowMajor> to_indices(const at::Tensor& t,
                                                                   const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kLong, name, ": expected dtype int64, got ",
                   t.scalar_type());
  TORCH_CHECK_VALUE(t.dim() == 2 && t.size(1) == K, name, ": expected shape (*, ", K, "), got ",
                    t.sizes());
  at::Tensor c = t.contiguous();
  return Eigen::Map<const Eigen::Matrix<long, Eigen::Dynamic, K, Eigen::RowMajor>>(
      reinterpret_cast<const long*>(c.data_ptr<int64_t>()), c.size(0), K);
}

// A checked (n,) vector of positive finite vertex masses.
Eigen::VectorXd vertex_masses(const at::Tensor& mass, long n);

// The collision aliases of n cloth vertices (core/aliases.h): None or an empty tensor for
// none, else a CPU int64 (n,) tensor of representatives; else a TypeError / ValueError naming
// the problem (`op` names the op).
std::vector<int64_t> to_aliases(const std::optional<at::Tensor>& aliases, long n, const char* op);

}  // namespace diffcloth::ops
