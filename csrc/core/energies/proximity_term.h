// The state of one proximity constraint at the start of the step, shared by the repulsion, the
// friction and the projection: its geometry (normal, weights, distance; core/proximity.h) and
// the one-sided cubic penalty E = k v^3 / (6 r), v = max(r - d, 0) (ArcSim's IneqCon::energy).
#pragma once

#include "core/energies/energy.h"
#include "core/proximity.h"

namespace diffcloth {

struct ProximityTerm {
  ProximityGeometry<double> geo;
  double g = 0, hh = 0;  // dE/dd and d^2E/dd^2
  bool active = false;   // r - d > 0
};

inline ProximityTerm proximity_term(const StepParameters& p, const double* x, int64_t c) {
  ProximityTerm t;
  const int64_t* vi = p.proximity_verts + 4 * c;
  V X[4];
  for (int a = 0; a < 4; ++a) X[a] = load3(x, vi[a]);
  t.geo = proximity_geometry(static_cast<ProximityKind>(p.proximity_kind[c]), X);
  if (!t.geo.ok) return t;
  const double r = p.repulsion_thickness, k = p.proximity_stiffness[c];
  const double viol = r - t.geo.d;
  if (!(viol > 0)) return t;
  t.g = -k * viol * viol / (2 * r);
  t.hh = k * viol / r;
  t.active = true;
  return t;
}

}  // namespace diffcloth
