// What made the step matrix A = M - sum c_e J_e lose positive definiteness: a message for the
// user that names the vertex where the factorization stopped, the faces whose stretching
// stiffness is indefinite or that are stretched far beyond their rest size, and the inputs
// (material, dt, wind, mass) that most likely caused it.
#pragma once

#include <cstdint>
#include <string>

#include "core/implicit_step.h"

namespace diffcloth {

// `vertex`: where the factorization stopped (-1 if unknown); `mass`: the n vertex masses.
std::string diagnose_indefinite_step(const ClothTopology& t, const StepParameters& p,
                                     const double* x, const double* v, const double* mass,
                                     int64_t vertex);

}  // namespace diffcloth
