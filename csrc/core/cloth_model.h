// The cloth model of ArcSim with the measured materials of Wang et al. 2011, written once over
// the scalar type so that the forward step evaluates it in double and the backward in dual
// numbers (see dual.h). Conventions: SI units, material coordinates in meters.
//
//  * stretching: Green strain G of each face, stiffness k(G) read from the material's 6x4
//    stretching table, force and (Gauss-Newton) Jacobian as in ArcSim;
//  * bending: dihedral-angle hinge, stiffness from the 3x5 bending table;
//  * wind: explicit per-face pressure and drag.
#pragma once

#include <algorithm>
#include <cmath>

#include "core/vec3.h"

namespace diffcloth {

constexpr double kPi = 3.14159265358979323846;

// Stiffness (k0, k1, k2, k3) of the stretching model at the strain state given by the
// right Cauchy-Green tensor C = F^T F (C00, C11, C01). `table` is the 6x4 stretching table,
// row-major. The interpolation weights (which table rows, how much) come out in `row` / `weight`
// for the gradient with respect to the table; `positive[c]` says whether k[c] is unclamped.
struct StiffnessWeights {
  int row[3];
  double weight[3];
  bool positive[4];
};

template <class T>
inline void stretching_stiffness(const T& C00, const T& C11, const T& C01, const double* table,
                                 T k[4], StiffnessWeights* wts) {
  const T diff = C00 - C11;
  const T root = safe_sqrt(4.0 * C01 * C01 + diff * diff);
  const T w = 0.5 * (C00 + C11 + root);  // largest eigenvalue
  T phi;                                 // direction of the largest principal stretch
  if (value(C01) == 0.0) {
    phi = T(value(C00) >= value(C11) ? 0.0 : 0.5 * kPi);
  } else {
    phi = abs_value(atan2_value(C01, w - C11));
  }
  T s = 6.0 * (safe_sqrt(w) - 1.0);  // strain level: 1 at the sampled strain 1/6
  // Clamps written so that a NaN lands inside the table, never indexes outside it.
  if (!(value(s) > 0.0)) s = T(0.0);
  if (value(s) > 1.0) s = T(1.0);
  T a = phi * (4.0 / (0.5 * kPi));  // 0..4 over the five sampled directions
  if (!(value(a) > 0.0)) a = T(0.0);
  if (value(a) > 4.0) a = T(4.0);
  int ia = static_cast<int>(value(a));
  if (ia > 3) ia = 3;
  const T fa = a - double(ia);
  const T w0 = 1.0 - s;
  const T w1 = s * (1.0 - fa);
  const T w2 = s * fa;
  const double* r0 = table;
  const double* r1 = table + 4 * (1 + ia);
  const double* r2 = table + 4 * (2 + ia);
  for (int c = 0; c < 4; ++c) {
    const T val = w0 * r0[c] + w1 * r1[c] + w2 * r2[c];
    const bool pos = value(val) > 0.0;
    k[c] = pos ? 2.0 * val : T(0.0);
    if (wts) wts->positive[c] = pos;
  }
  if (wts) {
    wts->row[0] = 0;
    wts->row[1] = 1 + ia;
    wts->row[2] = 2 + ia;
    wts->weight[0] = value(w0);
    wts->weight[1] = value(w1);
    wts->weight[2] = value(w2);
  }
}

// Bending stiffness of one material at curvature index `kappa_index` = kappa / (10 1/m), for a
// hinge whose material-space direction is `bias` in [0, 2] (units of 45 degrees). The 3x5 table
// is row-major. Returns the table entries used and their weights for the gradient.
struct BendingWeights {
  int entry[4];
  double weight[4];
  bool positive;
};

template <class T>
inline T bending_stiffness(const T& kappa_index, double bias, const double* table,
                           BendingWeights* wts) {
  T c = kappa_index;
  if (!(value(c) > 0.0)) c = T(0.0);  // also catches NaN
  if (value(c) > 4.0) c = T(4.0);
  int ic = static_cast<int>(value(c));
  if (ic > 3) ic = 3;
  const T fc = c - double(ic);
  double b = bias > 0.0 ? std::min(bias, 2.0) : 0.0;  // NaN-safe
  int ib = static_cast<int>(b);
  if (ib > 1) ib = 1;
  const double fb = b - ib;
  const int e00 = 5 * ib + ic, e01 = 5 * ib + ic + 1, e10 = 5 * (ib + 1) + ic,
            e11 = 5 * (ib + 1) + ic + 1;
  const T w00 = (1.0 - fb) * (1.0 - fc), w01 = (1.0 - fb) * fc, w10 = fb * (1.0 - fc),
          w11 = fb * fc;
  const T val = w00 * table[e00] + w01 * table[e01] + w10 * table[e10] + w11 * table[e11];
  const bool pos = value(val) > 0.0;
  if (wts) {
    wts->entry[0] = e00, wts->entry[1] = e01, wts->entry[2] = e10, wts->entry[3] = e11;
    wts->weight[0] = value(w00), wts->weight[1] = value(w01);
    wts->weight[2] = value(w10), wts->weight[3] = value(w11);
    wts->positive = pos;
  }
  return pos ? val : T(0.0);
}

// Signed dihedral angle of the hinge (x0, x1; x2 opposite in face A = (x0, x1, x2), x3 opposite
// in face B = (x1, x0, x3)) and its gradient g = d theta / d(x0, x1, x2, x3), closed form.
template <class T>
inline T dihedral_angle(const V3<T>& x0, const V3<T>& x1, const V3<T>& x2, const V3<T>& x3,
                        V3<T> g[4]) {
  const V3<T> e = x1 - x0;
  const V3<T> nA = cross(e, x2 - x0);
  const V3<T> nB = cross(x3 - x0, e);
  const T e2 = dot(e, e);
  const T el = safe_sqrt(e2);
  const T lA2 = dot(nA, nA), lB2 = dot(nB, nB);
  if (!(value(e2) > 0.0 && value(lA2) > 0.0 && value(lB2) > 0.0)) {
    // A collapsed edge or face has no dihedral angle: the hinge exerts no force.
    if (g)
      for (int k = 0; k < 4; ++k) g[k] = V3<T>();
    return T(0.0);
  }
  const T theta = atan2_value(dot(cross(nA, nB), e) / el, dot(nA, nB));
  if (g) {
    // d theta / d x2 = -nA |e| / |nA|^2 (= -unit normal / height), likewise for x3; the edge
    // vertices take the rest so that the gradient is translation and rotation invariant.
    const V3<T> g2 = nA * (-el / lA2);
    const V3<T> g3 = nB * (-el / lB2);
    const T tA = dot(x2 - x0, e) / e2;
    const T tB = dot(x3 - x0, e) / e2;
    g[2] = g2;
    g[3] = g3;
    g[0] = g2 * (tA - 1.0) + g3 * (tB - 1.0);
    g[1] = g2 * (-tA) + g3 * (-tB);
  }
  return theta;
}

// Wind force on one face (to be split a third per vertex): pressure on the normal component of
// the relative air velocity and tangential drag. `area` is the rest area.
template <class T>
inline V3<T> wind_force(const V3<T>& x0, const V3<T>& x1, const V3<T>& x2, const V3<T>& vrel,
                        double area, double air_density, double drag, V3<T>* pressure_part,
                        V3<T>* drag_part) {
  const V3<T> nr = cross(x1 - x0, x2 - x0);
  const T len = safe_sqrt(dot(nr, nr));
  if (!(value(len) > 0.0)) {  // collapsed triangle: no well-defined normal, no wind force
    if (pressure_part) *pressure_part = V3<T>();
    if (drag_part) *drag_part = V3<T>();
    return V3<T>();
  }
  const V3<T> n = nr * (1.0 / len);
  const T vn = dot(n, vrel);
  const V3<T> p = n * (area * abs_value(vn) * vn);
  const V3<T> d = (vrel - n * vn) * area;
  if (pressure_part) *pressure_part = p;
  if (drag_part) *drag_part = d;
  return p * air_density + d * drag;
}

}  // namespace diffcloth
