// Proximity repulsion: the penalty of each active proximity constraint, implicit as ArcSim's
// add_constraint_forces: A += dt^2 h grad grad^T, b -= dt (g + dt h grad.v) grad, with
// grad = (w_k n)_k over the constraint's cloth vertices (an obstacle vertex is not free). The
// adjoint, s = -dt g Y - dt^2 h Y W with Y = sum w_k n . y_k and W = sum w_k n . v'_k (cloth
// vertices), is differentiated through n, w and d, also in the obstacle positions, with dual
// numbers (few constraints: serial).
#include "core/contact.h"
#include "core/energies/proximity_term.h"

namespace diffcloth {
namespace {

// The pairs (none with the implicit contact, core/contact.h).
int64_t elements(const ClothTopology& t, const StepParameters& p) {
  return contact_is_implicit(p) ? 0 : p.num_proximity;
}

void assemble(const AssemblyContext& ctx) {
  const StepParameters& p = ctx.p;
  if (contact_is_implicit(p)) return;  // core/contact.h takes the pairs at the end of the step
  const double dt = p.dt, lead = position_lead(p);
  for_each_active(p, ctx.x, [&](const ProximityTerm& term) {
    const int64_t* vi = term.verts;
    const V& nrm = term.geo.n;
    const double* w = term.geo.w;
    double vdg = 0;
    for (int a = 0; a < 4; ++a)
      if (is_free(p, vi[a])) vdg += w[a] * dot(nrm, load3(ctx.v, vi[a]));
    double nn[9];
    outer_normal(nrm, nn);
    for (int a = 0; a < 4; ++a)
      if (is_free(p, vi[a]))
        add3(ctx.rhs, vi[a], nrm * (-dt * (term.g + lead * term.hh * vdg) * w[a]));
    add_constraint_blocks(ctx, vi, w, nn, dt * lead * term.hh);
  });
}

void adjoint(const AdjointContext& ctx) {
  const StepParameters& p = ctx.p;
  if (contact_is_implicit(p)) return;
  const StepGradients& g = ctx.g;
  if (!(g.x || g.v || g.obstacle_x)) return;
  const double dt = p.dt, r = p.repulsion_thickness, lead = position_lead(p);
  for_each_active(p, ctx.x, [&](const ProximityTerm& term) {
    const int64_t* vi = term.verts;
    using D = Dual<12>;
    V3<D> X[4];
    load_nodes_dual<12>(p, ctx.x, false, vi, 0, X);
    const ProximityGeometry<D> geo = proximity_geometry(term.kind, X, p.proximity_absolute);
    const D viol = r - geo.d, k = term.k0 * geo.m;
    const D gD = k * (-1.0 / (2 * r)) * viol * viol, hD = k * (1.0 / r) * viol;
    D Y(0.0), W(0.0);
    for (int a = 0; a < 4; ++a) {
      if (!is_free(p, vi[a])) continue;
      Y += geo.w[a] * dotc(geo.n, load3(ctx.y, vi[a]));
      W += geo.w[a] * dotc(geo.n, load3(ctx.w, vi[a]));
    }
    const D s = (-dt) * gD * Y - (dt * lead) * hD * Y * W;
    add_node_grads<12>(p, g.x, g.obstacle_x, vi, 0, s);
    if (g.v)
      for (int a = 0; a < 4; ++a)
        if (is_free(p, vi[a]))
          add3(g.v, vi[a], term.geo.n * (-dt * lead * term.hh * Y.v * term.geo.w[a]));
  });
}

}  // namespace

const Energy proximity_repulsion_energy{"proximity_repulsion", elements, assemble, adjoint};

}  // namespace diffcloth
