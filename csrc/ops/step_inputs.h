// The op-side lists generated from the step's input tables (core/step_inputs.h): the schema
// text of implicit_step, implicit_step_backward and implicit_step_profile, and the kernels'
// parameter lists.
#pragma once

#include "core/step_inputs.h"

// Schema text of the inputs: "Tensor x, Tensor v, ..., float dt, int topology_key, ...".
#define DC_SCHEMA_TENSOR(name, diff, kind, ctype, shape, check, doc) "Tensor " #name ", "
#define DC_SCHEMA_SCALAR(name, ctype, stype, kind, check, doc) stype " " #name ", "
#define DC_STEP_SCHEMA DC_STEP_TENSORS(DC_SCHEMA_TENSOR) DC_STEP_SCALARS(DC_SCHEMA_SCALAR)

// Kernel parameter lists.
#define DC_PARAM_TENSOR(name, diff, kind, ctype, shape, check, doc) const at::Tensor &name,
#define DC_PARAM_SCALAR(name, ctype, stype, kind, check, doc) ctype name,
#define DC_STEP_PARAMS DC_STEP_TENSORS(DC_PARAM_TENSOR) DC_STEP_SCALARS(DC_PARAM_SCALAR)
