// The parts of the implicit step (implicit_step.h) that its files share: the assembled system and
// its factor, the residual of the implicit Euler equations (implicit_step_system.cpp), used by
// the forward (implicit_step.cpp) and the backward (implicit_step_backward.cpp).
#pragma once

#include <chrono>
#include <memory>
#include <vector>

#include "core/implicit_step.h"

namespace diffcloth::detail {

// A (block storage), b and the vertex masses.
struct System {
  std::vector<double> blocks;  // 9 per block
  std::vector<double> rhs;     // 3n
  std::vector<double> mass;    // n
};

// The vertex masses: each face's density times its area, a third to each of its vertices.
void vertex_masses(const ClothTopology& t, const StepParameters& p, std::vector<double>* m);

// The positions the geometry-dependent data is read at (wind normals, bending-table angle).
inline const double* geometry_of(const StepParameters& p, const double* x) {
  return p.geometry_x ? p.geometry_x : x;
}

using Clock = std::chrono::steady_clock;

inline double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// Assembles A and b; `report` (if given) accumulates each energy's seconds and elements.
void assemble(const ClothTopology& t, const SystemPattern& sp, const StepParameters& p,
              const double* x, const double* v, System* sys, const ParallelFor& pfor,
              NewtonReport* report = nullptr);

// The pattern of A for the step's proximity pairs (ClothTopology::system_with).
// (`built`, if given: set when the pattern was built for this call rather than kept.)
std::shared_ptr<const SystemPattern> system_for(const ClothTopology& t, const StepParameters& p,
                                                bool* built = nullptr);

// The numeric factor of the assembled A; if A is not positive definite, an error that says why
// (core/step_diagnosis.h). `report` (if given) accumulates the seconds.
std::shared_ptr<CholeskyFactor> factor_blocks(const ClothTopology& t, const StepParameters& p,
                                              const SystemPattern& sp, const double* blocks,
                                              const double* mass, const double* x, const double* v,
                                              NewtonReport* report = nullptr);

// factor_blocks of an assembled system.
std::shared_ptr<CholeskyFactor> factor_system(const ClothTopology& t, const StepParameters& p,
                                              const SystemPattern& sp, const System& sys,
                                              const double* x, const double* v,
                                              NewtonReport* report = nullptr);

// The Euclidean norm.
double norm_of(const std::vector<double>& a);

// The residual system of the implicit Euler equations at end velocity w: the energies in
// residual mode (energy.h, position_lead) at x_e = x + dt w, with b - A (w - v) = -R(w).
struct Residual {
  std::vector<double> xe;  // x + dt w
  System sys;              // A' and b' at x_e
  std::vector<double> r;   // -R(w)
  // |R| / max(|M (w - v)|, dt |M g|): relative to the momentum change or, where the cloth
  // hardly moves, to the weight's impulse (|R| itself with neither)
  double relative = 0.0;
};

// The residual system at end velocity w (Residual); `report` as assemble's.
void residual_at(const ClothTopology& t, const SystemPattern& sp, const StepParameters& p,
                 const double* x, const double* v, const double* w, Residual* out,
                 const ParallelFor& pfor, NewtonReport* report = nullptr);

constexpr int kAndersonWindow = 20;

}  // namespace diffcloth::detail
