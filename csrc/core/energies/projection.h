// ArcSim's project_outside: after the solve, proximity pairs closer than the projection
// thickness move apart along their normal, mass-weighted, x' = x + P(x) + dt v'. A vertex in
// several pairs takes their displacements' average weighted by |dx|^2. Not an energy: it acts
// on the positions only; its adjoint takes dL/dx' directly.
#pragma once

#include <cstdint>
#include <vector>

#include "core/energies/energy.h"

namespace diffcloth {

// One pair to project: its four displacements.
struct ProjectionPiece {
  int64_t c;
  V dx[4];
};

// The pieces and, per vertex, sum |dx|^2 (wsum, n) and sum |dx|^2 dx (num, 3n).
void projection_pieces(const StepParameters& p, int64_t n, const double* x, const double* mass,
                       std::vector<ProjectionPiece>* pieces, std::vector<double>* wsum,
                       std::vector<double>* num);

// Adds the projection's displacement P(x) to `delta` (3n).
void projection(const StepParameters& p, int64_t n, const double* x, const double* mass,
                double* delta);

// Adds the projection's part of dL/dx and of dL/d(vertex mass) (ctx.g_mass), given dL/dx'.
void projection_adjoint(const AdjointContext& ctx, const double* grad_x_new);

}  // namespace diffcloth
