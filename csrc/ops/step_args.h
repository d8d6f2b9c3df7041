// The implicit step's arguments on the op side, shared by the kernels of the single step
// (step_ops.cpp) and of the batched step (step_batch_ops.cpp): the arguments as one struct
// generated from the input tables (core/step_inputs.h), their checks, their conversion to the
// core's StepParameters, and the topology cache (pattern and CHOLMOD analysis, one per mesh),
// with the replicas of a cached topology that the batched step's threads factorize on.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <memory>

#include "core/implicit_step.h"
#include "ops/step_inputs.h"

namespace diffcloth {

// The sizes named by the letters of the shape specs, bound by the first input that has them.
struct Sizes {
  int64_t of[128];
  Sizes() { std::fill(of, of + 128, -1); }
};

// Device, dtype and shape of `t` (made contiguous); binds the sizes that `shape` names first.
void check_tensor(at::Tensor& t, const char* name, at::ScalarType dtype, const char* shape,
                  Sizes* s);

// The step's inputs, one field per row of the tables.
#define DC_FIELD_TENSOR(name, diff, kind, ctype, shape, check, doc) at::Tensor name;
#define DC_FIELD_SCALAR(name, ctype, stype, kind, check, doc) ctype name;
struct Args {
  DC_STEP_TENSORS(DC_FIELD_TENSOR)
  DC_STEP_SCALARS(DC_FIELD_SCALAR)
};
#undef DC_FIELD_TENSOR
#undef DC_FIELD_SCALAR

// Every input against its row (device, dtype, shape, values) and the rules between them;
// makes the tensors contiguous. `topology_values` false: the values of the mesh's tensors
// (Topology rows) are not checked again (a batch's later scenes share scene 0's, checked).
void check_args(Args& a, bool topology_values = true);

// The cached topology of `key` (built from a's static inputs on first use; key < 0: built,
// not cached); raises if the key was registered for another mesh.
std::shared_ptr<ClothTopology> get_topology(int64_t key, const Args& a);
void release_topology(int64_t key);

// A topology for one thread of a batched step: `primary` (the cached topology of `key`) when
// no other thread holds it, else an idle replica of it (core/topology_replica.h), made when
// none is idle. Safe from any thread; give it back with return_topology.
std::shared_ptr<ClothTopology> lease_topology(int64_t key,
                                              const std::shared_ptr<ClothTopology>& primary);
void return_topology(int64_t key, const std::shared_ptr<ClothTopology>& primary,
                     std::shared_ptr<ClothTopology> leased);

// The core's parameters: one field per Array, Value and Param row of the tables.
StepParameters make_params(const Args& a);

}  // namespace diffcloth

// The kernels' Args from their parameter lists (DC_STEP_PARAMS), checked.
#define DC_INIT_TENSOR(name, diff, kind, ctype, shape, check, doc) name,
#define DC_INIT_SCALAR(name, ctype, stype, kind, check, doc) name,
#define DC_MAKE_ARGS                                                       \
  Args a{DC_STEP_TENSORS(DC_INIT_TENSOR) DC_STEP_SCALARS(DC_INIT_SCALAR)}; \
  check_args(a)
