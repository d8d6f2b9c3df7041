// Inertia: the lumped vertex masses on the diagonal of A (A = M - sum_e c_e J_e); in
// phi = b - A dv they give -m_i dv_i, whose adjoint is the masses' gradient.
#include "core/energies/energy.h"

namespace diffcloth {
namespace {

void assemble(const AssemblyContext& ctx) {
  for (int64_t i = 0; i < ctx.topo.num_vertices; ++i) {
    double* dst = ctx.blocks + 9 * ctx.system.diag_block[i];
    const double m = ctx.mass[i];
    dst[0] += m, dst[4] += m, dst[8] += m;
    // Air damping f = -c m v: A += dt c m I, b += dt f.
    const double a = ctx.p.dt * ctx.p.air_damping * m;
    dst[0] += a, dst[4] += a, dst[8] += a;
    for (int q = 0; q < 3; ++q) ctx.rhs[3 * i + q] -= a * ctx.v[3 * i + q];
  }
}

void adjoint(const AdjointContext& ctx) {
  const StepGradients& g = ctx.g;
  const double dt = ctx.p.dt, c = ctx.p.air_damping;
  for (int64_t i = 0; i < ctx.topo.num_vertices; ++i) {
    // phi_i = -m_i dv_i - dt c m_i (v_i + dv_i)
    double s = 0.0, yw = 0.0;
    for (int q = 0; q < 3; ++q) {
      s -= ctx.y[3 * i + q] * ctx.dv[3 * i + q];
      yw += ctx.y[3 * i + q] * ctx.w[3 * i + q];
    }
    if (g.density) ctx.g_mass[i] += s - dt * c * yw;
    if (g.air_damping) *g.air_damping -= dt * ctx.mass[i] * yw;
    if (g.v)
      for (int q = 0; q < 3; ++q) g.v[3 * i + q] -= dt * c * ctx.mass[i] * ctx.y[3 * i + q];
  }
}

}  // namespace

const Energy inertia_energy{"inertia", assemble, adjoint};

}  // namespace diffcloth
