// Proximity friction (ArcSim's add_friction_forces, IneqCon::friction): for each active
// proximity constraint, kinetic Coulomb friction on the tangential relative velocity v_t of its
// two primitives (an obstacle's vertices move with p.obstacle_v), f = -mu f_n v_t / |v_t|, with
// |f| / |v_t| capped at K / (dt sum w^2 / m) over the cloth vertices' masses, K =
// p.friction_cap. ArcSim's K = 1 stops the start velocity within the step, and the step's own
// load moves the pair again: a creep of dt a per step. A large K holds it (creep dt a / K), and
// the cap is reached only while mu f_n exceeds the load, Coulomb's static condition. Lagged in
// the normal force: b += dt f, A += dt w_i w_j (|f|/|v_t|) T with T = I - n n^T, over the
// cloth vertices; mu is p.friction, or p.obstacle_friction for a pair with an obstacle. The
// adjoint, s = -dt (|f|/|v_t|) (sum w y)^T T (sum w v'), is differentiated through n, w, d and
// the velocities (cloth and obstacle) with dual numbers; at the cap, also through the masses;
// below it, in mu (at mu = 0, the sliding pairs' derivative).
#include <algorithm>
#include <cmath>

#include "core/contact.h"
#include "core/energies/proximity_term.h"

namespace diffcloth {
namespace {

// The pairs with friction (none with the implicit contact).
int64_t elements(const ClothTopology& t, const StepParameters& p) {
  return !contact_is_implicit(p) && (p.friction > 0.0 || p.obstacle_friction > 0.0)
             ? p.num_proximity
             : 0;
}

void assemble(const AssemblyContext& ctx) {
  const StepParameters& p = ctx.p;
  if (contact_is_implicit(p)) return;  // core/contact.h takes the pairs at the end of the step
  if (!(p.friction > 0) && !(p.obstacle_friction > 0)) return;
  const double dt = p.dt;
  for_each_active(p, ctx.x, [&](const ProximityTerm& term) {
    const int64_t* vi = term.verts;
    const double mu = pair_friction(p, vi);
    if (!(mu > 0)) return;
    const V& nrm = term.geo.n;
    const double* w = term.geo.w;
    double nn[9];
    outer_normal(nrm, nn);
    V vrel;
    double inv_m = 0;
    for (int a = 0; a < 4; ++a) {
      vrel = vrel + node_v(p, ctx.v, vi[a]) * w[a];
      inv_m += w[a] * w[a] * inv_mass(p, ctx.mass, vi[a]);
    }
    const V tv = vrel - nrm * dot(nrm, vrel);
    const double vt = std::sqrt(dot(tv, tv));
    const double cap = p.friction_cap / (dt * inv_m);
    const double fbv = vt > 0 ? std::min(mu * (-term.g) / vt, cap) : cap;
    double T[9];  // I - n n^T
    for (int k = 0; k < 9; ++k) T[k] = (k % 4 == 0 ? 1.0 : 0.0) - nn[k];
    for (int a = 0; a < 4; ++a)
      if (is_free(p, vi[a])) add3(ctx.rhs, vi[a], tv * (-dt * w[a] * fbv));
    add_constraint_blocks(ctx, vi, w, T, dt * fbv);
  });
}

void adjoint(const AdjointContext& ctx) {
  const StepParameters& p = ctx.p;
  if (contact_is_implicit(p)) return;
  const StepGradients& g = ctx.g;
  const bool want_mu = g.friction || g.obstacle_friction;
  if (!(p.friction > 0) && !(p.obstacle_friction > 0) && !want_mu) return;
  if (!(g.x || g.v || g.density || g.obstacle_x || g.obstacle_v || want_mu)) return;
  const double dt = p.dt, r = p.repulsion_thickness;
  for_each_active(p, ctx.x, [&](const ProximityTerm& term) {
    const int64_t* vi = term.verts;
    const bool obstacle = has_obstacle(p, vi);
    const double mu = obstacle ? p.obstacle_friction : p.friction;
    double* g_mu = obstacle ? g.obstacle_friction : g.friction;
    if (!(mu > 0) && !g_mu) return;
    using D = Dual<24>;
    V3<D> X[4], Vs[4];
    load_nodes_dual<24>(p, ctx.x, false, vi, 0, X);
    load_nodes_dual<24>(p, ctx.v, true, vi, 12, Vs);
    const ProximityGeometry<D> geo = proximity_geometry(term.kind, X, p.proximity_absolute);
    const D viol = r - geo.d;
    const D fn = term.k0 * geo.m * (1.0 / (2 * r)) * viol * viol;
    V3<D> vrel, vnew, ysum;
    double inv_m = 0;
    D invm(0.0);
    for (int a = 0; a < 4; ++a) {
      vrel = vrel + Vs[a] * geo.w[a];
      if (!is_free(p, vi[a])) {  // an obstacle vertex: v' = v
        vnew = vnew + Vs[a] * geo.w[a];
        continue;
      }
      vnew = vnew + (Vs[a] + V3<D>::load(ctx.dv + 3 * vi[a])) * geo.w[a];
      ysum = ysum + V3<D>::load(ctx.y + 3 * vi[a]) * geo.w[a];
      inv_m += term.geo.w[a] * term.geo.w[a] / ctx.mass[vi[a]];
      invm += geo.w[a] * geo.w[a] * (1.0 / ctx.mass[vi[a]]);
    }
    const V3<D> tv = vrel - geo.n * dot(geo.n, vrel);
    const D vt = safe_sqrt(dot(tv, tv));
    const D cap = p.friction_cap / (dt * invm);
    const bool capped = !(vt.v > 0) || !(mu * fn.v / vt.v < cap.v);
    const D unit_fbv = capped ? cap : fn / vt;  // f/v per unit mu below the cap
    const D fbv = capped ? cap : mu * unit_fbv;
    const D bracket = dot(ysum, vnew) - dot(ysum, geo.n) * dot(geo.n, vnew);
    if (g_mu && !capped) *g_mu += -dt * unit_fbv.v * bracket.v;
    if (!(mu > 0)) return;  // no force: only the derivative in mu
    const D s = (-dt) * fbv * bracket;
    add_node_grads<24>(p, g.x, g.obstacle_x, vi, 0, s);
    add_node_grads<24>(p, g.v, g.obstacle_v, vi, 12, s);
    if (capped) {  // f/v = K / (dt sum w^2 / m): s is proportional to 1 / inv_mass
      for (int a = 0; a < 4; ++a) {
        if (!is_free(p, vi[a])) continue;
        const double wa = term.geo.w[a], m = ctx.mass[vi[a]];
        ctx.g_mass[vi[a]] += s.v * wa * wa / (inv_m * m * m);
      }
    }
  });
}

}  // namespace

const Energy proximity_friction_energy{"proximity_friction", elements, assemble, adjoint};

}  // namespace diffcloth
