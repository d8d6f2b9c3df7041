// The factors kept between implicit_step and its backward (factor_registry.cpp).
#pragma once

#include <cstdint>
#include <memory>

#include "core/cholmod_solver.h"

namespace diffcloth {

// Keeps L and returns its id, or -1 (nothing kept) past the memory limit.
int64_t store_factor(std::shared_ptr<CholeskyFactor> L);
// The factor of that id, or null (released, or never kept).
std::shared_ptr<CholeskyFactor> find_factor(int64_t id);

}  // namespace diffcloth
