// Proximity friction (ArcSim's add_friction_forces): for each active proximity constraint,
// kinetic Coulomb friction on the tangential relative velocity v_t of its two primitives,
// f = -mu f_n v_t / |v_t| capped at the force that stops them within the step, lagged in the
// normal force: b += dt f, A += dt w_i w_j (|f|/|v_t|) T with T = I - n n^T. The adjoint,
// s = -dt (|f|/|v_t|) (sum w y)^T T (sum w v'), is differentiated through n, w, d and v with
// dual numbers; at the cap, also through the masses.
#include <algorithm>
#include <cmath>

#include "core/energies/proximity_term.h"

namespace diffcloth {
namespace {

void assemble(const AssemblyContext& ctx) {
  const StepParameters& p = ctx.p;
  if (!(p.friction > 0)) return;
  const double dt = p.dt;
  for_each_active(p, ctx.x, [&](const ProximityTerm& term) {
    const int64_t* vi = term.verts;
    const V& nrm = term.geo.n;
    const double* w = term.geo.w;
    double nn[9];
    outer_normal(nrm, nn);
    V vrel;
    double inv_mass = 0;
    for (int a = 0; a < 4; ++a) {
      vrel = vrel + load3(ctx.v, vi[a]) * w[a];
      inv_mass += w[a] * w[a] / ctx.mass[vi[a]];
    }
    const V tv = vrel - nrm * dot(nrm, vrel);
    const double vt = std::sqrt(dot(tv, tv));
    const double cap = 1.0 / (dt * inv_mass);
    const double fbv = vt > 0 ? std::min(p.friction * (-term.g) / vt, cap) : cap;
    double T[9];  // I - n n^T
    for (int k = 0; k < 9; ++k) T[k] = (k % 4 == 0 ? 1.0 : 0.0) - nn[k];
    for (int a = 0; a < 4; ++a) add3(ctx.rhs, vi[a], tv * (-dt * w[a] * fbv));
    add_constraint_blocks(ctx, vi, w, T, dt * fbv);
  });
}

void adjoint(const AdjointContext& ctx) {
  const StepParameters& p = ctx.p;
  const StepGradients& g = ctx.g;
  if (!(p.friction > 0) || !(g.x || g.v || g.density)) return;
  const double dt = p.dt, r = p.repulsion_thickness;
  for_each_active(p, ctx.x, [&](const ProximityTerm& term) {
    const int64_t* vi = term.verts;
    const double k = term.k;
    using D = Dual<24>;
    V3<D> X[4], Vs[4];
    load_dual<24>(ctx.x, vi, 4, 0, X);
    load_dual<24>(ctx.v, vi, 4, 12, Vs);
    const ProximityGeometry<D> geo = proximity_geometry(term.kind, X);
    const D viol = r - geo.d;
    const D fn = (k / (2 * r)) * viol * viol;
    V3<D> vrel, vnew, ysum;
    double inv_mass = 0;
    for (int a = 0; a < 4; ++a) {
      vrel = vrel + Vs[a] * geo.w[a];
      vnew = vnew + (Vs[a] + V3<D>::load(ctx.dv + 3 * vi[a])) * geo.w[a];
      ysum = ysum + V3<D>::load(ctx.y + 3 * vi[a]) * geo.w[a];
      inv_mass += term.geo.w[a] * term.geo.w[a] / ctx.mass[vi[a]];
    }
    const V3<D> tv = vrel - geo.n * dot(geo.n, vrel);
    const D vt = safe_sqrt(dot(tv, tv));
    D invm(0.0);
    for (int a = 0; a < 4; ++a) invm += geo.w[a] * geo.w[a] * (1.0 / ctx.mass[vi[a]]);
    const D cap = 1.0 / (dt * invm);
    const bool capped = !(vt.v > 0) || !(p.friction * fn.v / vt.v < cap.v);
    const D fbv = capped ? cap : p.friction * fn / vt;
    const D s = (-dt) * fbv * (dot(ysum, vnew) - dot(ysum, geo.n) * dot(geo.n, vnew));
    if (g.x)
      for (int a = 0; a < 4; ++a)
        for (int q = 0; q < 3; ++q) g.x[3 * vi[a] + q] += s.d[3 * a + q];
    if (g.v)
      for (int a = 0; a < 4; ++a)
        for (int q = 0; q < 3; ++q) g.v[3 * vi[a] + q] += s.d[12 + 3 * a + q];
    if (capped) {  // f/v = 1 / (dt sum w^2 / m): s is proportional to 1 / inv_mass
      for (int a = 0; a < 4; ++a) {
        const double wa = term.geo.w[a], m = ctx.mass[vi[a]];
        ctx.g_mass[vi[a]] += (s.v / cap.v) * wa * wa / (dt * inv_mass * inv_mass * m * m);
      }
    }
  });
}

}  // namespace

const Energy proximity_friction_energy{"proximity_friction", assemble, adjoint};

}  // namespace diffcloth
