// Handles: springs of stiffness kh from the handle nodes to their targets,
// E = kh/2 |x - target|^2, implicit as ArcSim's EqCon (add_constraint_forces):
// A += dt^2 kh I, b += dt (f + dt J v) (without the dt^2 J v term when
// !!p.no_handle_velocity, REFERENCE's formula).
#include "core/energies/energy.h"

namespace diffcloth {
namespace {

// The handle nodes.
int64_t elements(const ClothTopology& t, const StepParameters& p) { return p.num_handles; }

void assemble(const AssemblyContext& ctx) {
  const StepParameters& p = ctx.p;
  const double dt = p.dt;
  const double kh = p.handle_stiffness;
  const double c = dt * position_lead(p) * kh;  // dt^2 kh (0 for the residual, energy.h)
  const double kv = !p.no_handle_velocity ? c : 0.0;
  for (int64_t k = 0; k < p.num_handles; ++k) {
    const int64_t i = p.handle_nodes[k];
    double* dst = ctx.blocks + 9 * ctx.system.diag_block[i];
    dst[0] += c, dst[4] += c, dst[8] += c;
    for (int q = 0; q < 3; ++q)
      ctx.rhs[3 * i + q] +=
          -dt * kh * (ctx.x[3 * i + q] - p.handle_targets[3 * k + q]) - kv * ctx.v[3 * i + q];
  }
}

// phi_i = -dt kh (x_i - target) - dt^2 kh v'_i (without the velocity term: -dt^2 kh dv_i,
// from A alone).
void adjoint(const AdjointContext& ctx) {
  const StepParameters& p = ctx.p;
  const StepGradients& g = ctx.g;
  const double dt = p.dt;
  const double kh = p.handle_stiffness;
  const double lead = position_lead(p);
  const double* vel = !p.no_handle_velocity ? ctx.v_new : ctx.dv;
  for (int64_t k = 0; k < p.num_handles; ++k) {
    const int64_t i = p.handle_nodes[k];
    for (int q = 0; q < 3; ++q) {
      const double yi = ctx.y[3 * i + q];
      if (g.x) g.x[3 * i + q] += -dt * kh * yi;
      if (g.v && !p.no_handle_velocity) g.v[3 * i + q] += -dt * lead * kh * yi;
      if (g.handle_targets) g.handle_targets[3 * k + q] += dt * kh * yi;
      if (g.handle_stiffness)
        *g.handle_stiffness += yi * (-dt * (ctx.x[3 * i + q] - p.handle_targets[3 * k + q]) -
                                     dt * lead * vel[3 * i + q]);
    }
  }
}

}  // namespace

const Energy handles_energy{"handles", elements, assemble, adjoint};

}  // namespace diffcloth
