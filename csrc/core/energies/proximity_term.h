// The state of one proximity constraint at the start of the step, shared by the repulsion, the
// friction and the projection: its geometry (normal, weights, distance; core/proximity.h) and
// the one-sided cubic penalty E = k v^3 / (6 r), v = max(r - d, 0) (ArcSim's IneqCon::energy).
// Indices from n on are obstacle vertices (p.obstacle_x, p.obstacle_v): fixed in the solve,
// with no mass of their own (ArcSim's non-free nodes), their positions and velocities inputs
// with gradients.
#pragma once

#include "core/energies/energy.h"
#include "core/proximity.h"

namespace diffcloth {

struct ProximityTerm {
  const int64_t* verts;  // its four vertices
  ProximityKind kind;
  double k0;  // the stiffness input (collision stiffness times area)
  double k;   // k0 times the pair's mollifier (geo.m): the penalty's stiffness
  ProximityGeometry<double> geo;
  double g = 0, hh = 0;  // dE/dd and d^2E/dd^2
  bool active = false;   // r - d > 0
};

// Is node i a cloth vertex (free in the solve)?
inline bool is_free(const StepParameters& p, int64_t i) { return i < p.num_vertices; }

// Position (cloth: from `cloth`, obstacle: p.obstacle_x) and velocity of node i.
inline V node_x(const StepParameters& p, const double* cloth, int64_t i) {
  return is_free(p, i) ? load3(cloth, i) : load3(p.obstacle_x, i - p.num_vertices);
}
inline V node_v(const StepParameters& p, const double* cloth, int64_t i) {
  return is_free(p, i) ? load3(cloth, i) : load3(p.obstacle_v, i - p.num_vertices);
}
// 1 / mass of node i (0 for an obstacle vertex).
inline double inv_mass(const StepParameters& p, const double* mass, int64_t i) {
  return is_free(p, i) ? 1.0 / mass[i] : 0.0;
}
// Where the gradient of node i's coordinates goes: the cloth's buffer or `obstacle` (either
// may be null: not wanted).
inline double* node_grad(const StepParameters& p, double* cloth, double* obstacle, int64_t i) {
  if (is_free(p, i)) return cloth ? cloth + 3 * i : nullptr;
  return obstacle ? obstacle + 3 * (i - p.num_vertices) : nullptr;
}
// Does the constraint hold an obstacle vertex? Its friction coefficient is then
// p.obstacle_friction, else p.friction.
inline bool has_obstacle(const StepParameters& p, const int64_t* verts) {
  for (int a = 0; a < 4; ++a)
    if (!is_free(p, verts[a])) return true;
  return false;
}
inline double pair_friction(const StepParameters& p, const int64_t* verts) {
  return has_obstacle(p, verts) ? p.obstacle_friction : p.friction;
}

// The four nodes' coordinates as dual variables offset.. offset + 11.
template <int N>
inline void load_nodes_dual(const StepParameters& p, const double* cloth, bool velocities,
                            const int64_t* vi, int offset, V3<Dual<N>>* out) {
  for (int a = 0; a < 4; ++a) {
    const V q = velocities ? node_v(p, cloth, vi[a]) : node_x(p, cloth, vi[a]);
    out[a] = V3<Dual<N>>(Dual<N>::variable(q.x, offset + 3 * a),
                         Dual<N>::variable(q.y, offset + 3 * a + 1),
                         Dual<N>::variable(q.z, offset + 3 * a + 2));
  }
}

// Adds the derivatives offset.. offset + 11 of s to the nodes' gradients.
template <int N>
inline void add_node_grads(const StepParameters& p, double* cloth, double* obstacle,
                           const int64_t* vi, int offset, const Dual<N>& s) {
  for (int a = 0; a < 4; ++a) {
    double* gp = node_grad(p, cloth, obstacle, vi[a]);
    if (gp)
      for (int q = 0; q < 3; ++q) gp[q] += s.d[offset + 3 * a + q];
  }
}

inline ProximityTerm proximity_term(const StepParameters& p, const double* x, int64_t c) {
  ProximityTerm t;
  t.verts = p.proximity_verts + 4 * c;
  t.kind = static_cast<ProximityKind>(p.proximity_kind[c]);
  t.k0 = t.k = p.proximity_stiffness[c];
  V X[4];
  for (int a = 0; a < 4; ++a) X[a] = node_x(p, x, t.verts[a]);
  t.geo = proximity_geometry(t.kind, X, p.proximity_absolute);
  if (!t.geo.ok) return t;
  t.k *= t.geo.m;
  const double r = p.repulsion_thickness, k = t.k;
  const double viol = r - t.geo.d;
  if (!(viol > 0)) return t;
  t.g = -k * viol * viol / (2 * r);
  t.hh = k * viol / r;
  t.active = true;
  return t;
}

// Calls fn(term) for each active constraint, in order.
template <class F>
inline void for_each_active(const StepParameters& p, const double* x, F&& fn) {
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const ProximityTerm term = proximity_term(p, x, c);
    if (term.active) fn(term);
  }
}

// n n^T, row-major.
inline void outer_normal(const V& n, double nn[9]) {
  const double* a = &n.x;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) nn[3 * r + c] = a[r] * a[c];
}

// Adds s w_a w_c M to the blocks (vi[a], vi[c]) of A, upper triangle, for the constraint's
// cloth vertices.
inline void add_constraint_blocks(const AssemblyContext& ctx, const int64_t* vi, const double* w,
                                  const double M[9], double s) {
  for (int a = 0; a < 4; ++a)
    for (int c = 0; c < 4; ++c)
      if (vi[a] <= vi[c] && is_free(ctx.p, vi[c]))
        add_block(ctx.system, ctx.blocks, vi[a], vi[c], M, s * w[a] * w[c]);
}

}  // namespace diffcloth
