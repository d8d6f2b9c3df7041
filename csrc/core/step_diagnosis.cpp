#include "core/step_diagnosis.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <string>

#include "core/cloth_model.h"

namespace diffcloth {
namespace {

using V = V3<double>;

V load(const double* p, int64_t i) { return V(p[3 * i], p[3 * i + 1], p[3 * i + 2]); }

std::string fmt(const char* format, double a) {
  char buf[64];
  std::snprintf(buf, sizeof(buf), format, a);
  return buf;
}

// The state of one face: its largest principal stretch and stiffness (k0, k1, k2, k3).
struct FaceState {
  double stretch = 1.0;
  double k[4] = {0, 0, 0, 0};
  bool indefinite() const { return k[1] * k[1] > k[0] * k[2]; }
  double ratio() const { return k[0] * k[2] > 0.0 ? k[1] * k[1] / (k[0] * k[2]) : INFINITY; }
};

FaceState face_state(const ClothTopology& t, const StepParameters& p, const double* x, int64_t f) {
  V xu, xv;
  for (int a = 0; a < 3; ++a) {
    const V xa = load(x, t.faces[3 * f + a]);
    xu = xu + xa * t.face_du[3 * f + a];
    xv = xv + xa * t.face_dv[3 * f + a];
  }
  const double C00 = dot(xu, xu), C11 = dot(xv, xv), C01 = dot(xu, xv);
  FaceState s;
  const double w =
      0.5 * (C00 + C11 + std::sqrt(4.0 * C01 * C01 + (C00 - C11) * (C00 - C11)));  // largest
  s.stretch = std::sqrt(std::max(w, 0.0));
  const double* table = p.stretching + 24 * t.face_material[f];
  if (p.stretching_grid)
    stretching_stiffness_grid(C00, C11, C01, table, s.k, nullptr);
  else
    stretching_stiffness(C00, C11, C01, table, s.k, nullptr);
  return s;
}

}  // namespace

std::string diagnose_indefinite_step(const ClothTopology& t, const StepParameters& p,
                                     const double* x, const double* v, const double* mass,
                                     int64_t vertex) {
  const int64_t n = t.num_vertices;
  std::string msg = "the step matrix is not positive definite";
  if (vertex >= 0 && vertex < n)
    msg += " (the factorization stopped at vertex " + std::to_string(vertex) + ")";
  std::string causes;
  auto cause = [&](const std::string& c) { causes += (causes.empty() ? "" : "; ") + c; };

  if (vertex >= 0 && vertex < n && !(mass[vertex] > 0.0))
    cause("vertex " + std::to_string(vertex) + " has mass " + fmt("%.3g", mass[vertex]) +
          " kg: it belongs to no face with positive density and area (likely cause: the mesh or "
          "the material's density)");

  // Indefinite stretching stiffness: k1^2 > k0 k2, the table's c12 against c11 and c22.
  int64_t indefinite = 0, worst = -1, near = -1;
  double worst_ratio = 0.0, max_stretch = 1.0, near_stretch = 1.0;
  int64_t most_stretched = -1;
  for (int64_t f = 0; f < t.num_faces; ++f) {
    const FaceState s = face_state(t, p, x, f);
    const bool touches = vertex >= 0 && (t.faces[3 * f] == vertex || t.faces[3 * f + 1] == vertex ||
                                         t.faces[3 * f + 2] == vertex);
    if (s.indefinite()) {
      ++indefinite;
      if (s.ratio() > worst_ratio) worst_ratio = s.ratio(), worst = f;
      if (touches && near < 0) near = f;
    }
    if (s.stretch > max_stretch) max_stretch = s.stretch, most_stretched = f;
    if (touches) near_stretch = std::max(near_stretch, s.stretch);
  }
  if (indefinite > 0) {
    const int64_t f = near >= 0 ? near : worst;
    const FaceState s = face_state(t, p, x, f);
    cause("the stretching stiffness is indefinite (k1^2 > k0 k2) at " + std::to_string(indefinite) +
          " of " + std::to_string(t.num_faces) + " faces, e.g. face " + std::to_string(f) +
          " (material " + std::to_string(t.face_material[f]) + ", stretched " +
          fmt("%.3g", s.stretch) + "x): k0 = " + fmt("%.4g", s.k[0]) +
          ", k1 = " + fmt("%.4g", s.k[1]) + ", k2 = " + fmt("%.4g", s.k[2]) +
          " N/m (likely cause: the "
          "material, whose stretching table has c12 too large against c11 c22 where these "
          "faces read it)");
  }
  // A state far from rest: earlier steps diverged.
  if (max_stretch > 3.0) {
    double vmax = 0.0;
    for (int64_t i = 0; i < n; ++i) vmax = std::max(vmax, std::sqrt(dot(load(v, i), load(v, i))));
    std::string c = "the cloth is stretched up to " + fmt("%.3g", max_stretch) +
                    "x its rest size (face " + std::to_string(most_stretched) + ")";
    if (vertex >= 0 && vertex < n) c += ", " + fmt("%.3g", near_stretch) + "x at the vertex";
    c += ", and moves at up to " + fmt("%.3g", vmax) +
         " m/s, so earlier steps diverged (likely causes: dt = " + fmt("%.3g", p.dt) +
         " s too large for the material's stiffness";
    if (p.wind_density != 0.0 || p.wind_drag != 0.0) {
      const double speed = std::sqrt(p.wind_velocity[0] * p.wind_velocity[0] +
                                     p.wind_velocity[1] * p.wind_velocity[1] +
                                     p.wind_velocity[2] * p.wind_velocity[2]);
      c +=
          ", the wind (" + fmt("%.3g", speed) + " m/s" +
          (p.wind_explicit ? std::string(", with the explicit wind force, which overshoots at high "
                                         "speed: ModelOptions(wind=\"integrated\") does not")
                           : std::string()) +
          ")";
    }
    if (p.num_handles > 0) c += ", handle stiffness " + fmt("%.3g", p.handle_stiffness) + " N/m";
    c += ", or large external forces)";
    cause(c);
  }
  // Faces too stiff for their mass to factor in float64: slivers or tiny faces at rest.
  double worst_cond = 0.0;
  int64_t ill = -1;
  for (int64_t f = 0; f < t.num_faces; ++f) {
    const int64_t mat = t.face_material[f];
    double g2 = 0.0;
    for (int a = 0; a < 3; ++a)
      g2 +=
          t.face_du[3 * f + a] * t.face_du[3 * f + a] + t.face_dv[3 * f + a] * t.face_dv[3 * f + a];
    const FaceState s = face_state(t, p, x, f);
    const double kmax = std::max(std::max(s.k[0], s.k[2]), s.k[3]);
    const double cond = 3.0 * p.dt * (p.dt + p.damping[mat]) * kmax * g2 / p.density[mat];
    if (cond > worst_cond) worst_cond = cond, ill = f;
  }
  if (worst_cond > 1e13)
    cause("face " + std::to_string(ill) +
          " is too stiff for its mass to factor in float64 (stiffness " + "over mass " +
          fmt("%.3g", worst_cond) + " per step, expected below 1e13): its rest " +
          "shape is a sliver or tiny (rest area " + fmt("%.3g", t.face_area[ill]) +
          " m^2; likely cause: the mesh, remesh it)");
  if (causes.empty())
    causes =
        "no face is indefinite or far stretched and every mass is positive; check the "
        "handle and proximity stiffnesses and that the inputs are of a physical size";
  return msg + ": " + causes;
}

}  // namespace diffcloth
