// The factors kept between implicit_step and its backward (factor_registry.cpp).
#pragma once

#include <cstdint>
#include <memory>

#include "core/factor_reuse.h"

namespace diffcloth {

// Keeps L (a step's solve, core/factor_reuse.h) and returns its id, or -1 (nothing kept) past
// the memory limit.
int64_t store_factor(std::shared_ptr<StepFactor> L);
// The factor of that id, or null (released, or never kept).
std::shared_ptr<StepFactor> find_factor(int64_t id);

// This thread's totals of the linear solves of its steps (backward: of their backwards), for
// implicit_step_solver_totals (step_ops.cpp).
SolveCounts& solver_totals(bool backward);

}  // namespace diffcloth
