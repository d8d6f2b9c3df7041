// Inertia: the lumped vertex masses on the diagonal of A (A = M - sum_e c_e J_e); in
// phi = b - A dv they give -m_i dv_i, whose adjoint is the masses' gradient.
#include "core/energies/energy.h"

namespace diffcloth {
namespace {

// The vertices.
int64_t elements(const ClothTopology& t, const StepParameters& p) { return t.num_vertices; }

void assemble(const AssemblyContext& ctx) {
  for (int64_t i = 0; i < ctx.topo.num_vertices; ++i) {
    double* dst = ctx.blocks + 9 * ctx.system.diag_block[i];
    const double m = ctx.mass[i];
    dst[0] += m, dst[4] += m, dst[8] += m;
  }
}

void adjoint(const AdjointContext& ctx) {
  if (!ctx.g.density) return;
  for (int64_t i = 0; i < ctx.topo.num_vertices; ++i) {
    double s = 0.0;
    for (int q = 0; q < 3; ++q) s -= ctx.y[3 * i + q] * ctx.dv[3 * i + q];
    ctx.g_mass[i] += s;
  }
}

}  // namespace

const Energy inertia_energy{"inertia", elements, assemble, adjoint};

}  // namespace diffcloth
