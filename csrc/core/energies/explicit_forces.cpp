// Explicit forces: gravity m_i g and the external force per vertex, b += dt f.
#include "core/energies/energy.h"

namespace diffcloth {
namespace {

// The vertices.
int64_t elements(const ClothTopology& t, const StepParameters& p) { return t.num_vertices; }

void assemble(const AssemblyContext& ctx) {
  const StepParameters& p = ctx.p;
  for (int64_t i = 0; i < ctx.topo.num_vertices; ++i)
    for (int q = 0; q < 3; ++q) {
      double f = ctx.mass[i] * p.gravity[q];
      if (p.external_force) f += p.external_force[3 * i + q];
      ctx.rhs[3 * i + q] += p.dt * f;
    }
}

void adjoint(const AdjointContext& ctx) {
  const StepParameters& p = ctx.p;
  const StepGradients& g = ctx.g;
  const double dt = p.dt;
  const int64_t n = ctx.topo.num_vertices;
  if (g.density)
    for (int64_t i = 0; i < n; ++i) {
      double s = 0.0;
      for (int q = 0; q < 3; ++q) s += ctx.y[3 * i + q] * (dt * p.gravity[q]);
      ctx.g_mass[i] += s;
    }
  if (g.gravity)
    for (int64_t i = 0; i < n; ++i)
      for (int q = 0; q < 3; ++q) g.gravity[q] += dt * ctx.mass[i] * ctx.y[3 * i + q];
  if (g.external_force)
    for (int64_t k = 0; k < 3 * n; ++k) g.external_force[k] += dt * ctx.y[k];
}

}  // namespace

const Energy explicit_forces_energy{"explicit_forces", elements, assemble, adjoint};

}  // namespace diffcloth
