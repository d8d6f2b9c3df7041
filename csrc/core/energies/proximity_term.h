// The state of one proximity constraint at the start of the step, shared by the repulsion, the
// friction and the projection: its geometry (normal, weights, distance; core/proximity.h) and
// the one-sided cubic penalty E = k v^3 / (6 r), v = max(r - d, 0) (ArcSim's IneqCon::energy).
#pragma once

#include "core/energies/energy.h"
#include "core/proximity.h"

namespace diffcloth {

struct ProximityTerm {
  const int64_t* verts;  // its four vertices
  ProximityKind kind;
  double k;  // stiffness
  ProximityGeometry<double> geo;
  double g = 0, hh = 0;  // dE/dd and d^2E/dd^2
  bool active = false;   // r - d > 0
};

inline ProximityTerm proximity_term(const StepParameters& p, const double* x, int64_t c) {
  ProximityTerm t;
  t.verts = p.proximity_verts + 4 * c;
  t.kind = static_cast<ProximityKind>(p.proximity_kind[c]);
  t.k = p.proximity_stiffness[c];
  V X[4];
  for (int a = 0; a < 4; ++a) X[a] = load3(x, t.verts[a]);
  t.geo = proximity_geometry(t.kind, X);
  if (!t.geo.ok) return t;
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

// Adds s w_a w_c M to the blocks (vi[a], vi[c]) of A, upper triangle, for the constraint's four
// vertices.
inline void add_constraint_blocks(const AssemblyContext& ctx, const int64_t* vi, const double* w,
                                  const double M[9], double s) {
  for (int a = 0; a < 4; ++a)
    for (int c = 0; c < 4; ++c)
      if (vi[a] <= vi[c]) add_block(ctx.system, ctx.blocks, vi[a], vi[c], M, s * w[a] * w[c]);
}

}  // namespace diffcloth
