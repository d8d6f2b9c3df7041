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
// row-major. k is linear in the table where it is not clamped: k[c] = sum_r dk[r][c] T[r][c],
// and `wts->dk` returns those coefficients for the gradient with respect to the table.
struct StiffnessWeights {
  double dk[6][4];
};

// The table interpolation at one (direction, strain level) point: level 0 is row 0, level 1
// rows 1 + ia and 2 + ia with weights 1 - fa and fa.
struct TablePoint {
  int ia;
  double s, fa;
};

// Direction and strain level of the largest principal stretch of C (double or dual).
template <class T>
inline void table_point(const T& C00, const T& C11, const T& C01, T* a_out, T* s_out) {
  const T diff = C00 - C11;
  const T root = safe_sqrt(4.0 * C01 * C01 + diff * diff);
  const T w = 0.5 * (C00 + C11 + root);  // largest eigenvalue
  // The direction of the largest principal stretch, |atan2(C01, w - C11)| (ArcSim's), written
  // as the principal axis' angle |atan2(2 C01, C00 - C11)| / 2: the same value, without the
  // cancellation in w - C11 where C11 > C00 and C01 is near zero, whose derivative (a ratio of
  // two rounding-level numbers) reached 1e8 on a cloth lying flat.
  const T phi = 0.5 * abs_value(atan2_value(2.0 * C01, diff));
  T s = 6.0 * (safe_sqrt(w) - 1.0);  // strain level: 1 at the sampled strain 1/6
  // Clamps written so that a NaN lands inside the table, never indexes outside it.
  if (!(value(s) > 0.0)) s = T(0.0);
  if (value(s) > 1.0) s = T(1.0);
  T a = phi * (4.0 / (0.5 * kPi));  // 0..4 over the five sampled directions
  if (!(value(a) > 0.0)) a = T(0.0);
  if (value(a) > 4.0) a = T(4.0);
  *a_out = a;
  *s_out = s;
}

// The direction of the largest principal stretch is undefined where the two principal stretches
// are equal, and its derivative grows as 1 / (lambda_1 - lambda_2) near there: a cloth resting flat
// (strained alike in every direction, to rounding) would take the table's direction from rounding
// noise, and its derivative from that noise too. Near an isotropic strain the directional samples
// therefore blend into their mean over directions (the trapezoidal mean of rows 1-5 over 0-90
// degrees) with weight 1 - beta, beta = D^2 / (D^2 + kIsotropyScale^2), D = lambda_1 - lambda_2 of
// C (the table's own value where D >> kIsotropyScale: 1 - beta < 1e-4 from D = 1e-2 on).
constexpr double kIsotropyScale = 1e-4;

template <class T>
inline void stretching_stiffness(const T& C00, const T& C11, const T& C01, const double* table,
                                 T k[4], StiffnessWeights* wts) {
  T a, s;
  table_point(C00, C11, C01, &a, &s);
  int ia = static_cast<int>(value(a));
  if (ia > 3) ia = 3;
  const T fa = a - double(ia);
  const T diff = C00 - C11;
  const T D2 = 4.0 * C01 * C01 + diff * diff;  // (lambda_1 - lambda_2)^2
  const T beta = D2 / (D2 + kIsotropyScale * kIsotropyScale);
  const T w0 = 1.0 - s;
  const T w1 = s * beta * (1.0 - fa);
  const T w2 = s * beta * fa;
  const T wm = s * (1.0 - beta);  // the mean over directions
  static constexpr double kMean[6] = {0.0, 0.125, 0.25, 0.25, 0.25, 0.125};
  const double* r0 = table;
  const double* r1 = table + 4 * (1 + ia);
  const double* r2 = table + 4 * (2 + ia);
  if (wts) std::fill(&wts->dk[0][0], &wts->dk[0][0] + 24, 0.0);
  for (int c = 0; c < 4; ++c) {
    double mean = 0.0;
    for (int r = 1; r < 6; ++r) mean += kMean[r] * table[4 * r + c];
    const T val = w0 * r0[c] + w1 * r1[c] + w2 * r2[c] + wm * mean;
    const bool pos = value(val) > 0.0;
    k[c] = pos ? 2.0 * val : T(0.0);
    if (wts && pos) {
      wts->dk[0][c] += 2.0 * value(w0);
      wts->dk[1 + ia][c] += 2.0 * value(w1);
      wts->dk[2 + ia][c] += 2.0 * value(w2);
      for (int r = 1; r < 6; ++r) wts->dk[r][c] += 2.0 * value(wm) * kMean[r];
    }
  }
}

// ArcSim's cache of the same function (dde.cpp, evaluate_stretching_samples and
// stretching_stiffness): samples on a 30 x 30 x 30 grid over (G00, G11, |G01|), G00 and G11
// from -0.25 and |G01| from 0 in steps of 1/30, each sample max(0, 2 value) of the bilinear
// table interpolation; read trilinearly, clamped to the grid. The paper's code evaluates it
// with PyTorch's grid_sampler (align_corners, border padding), as here.
constexpr int kStretchGrid = 30;

// The table point of grid sample (i, j, k): C00 = 0.5 + i/15, C11 = 0.5 + j/15, C01 = k/15;
// at k = 0 the direction is 0 where C00 >= C11, else 90 degrees (as ArcSim).
inline const TablePoint& stretch_grid_point(int i, int j, int k) {
  struct Grid {
    TablePoint p[kStretchGrid * kStretchGrid * kStretchGrid];
    Grid() {
      const int n = kStretchGrid;
      for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j)
          for (int k = 0; k < n; ++k) {
            const double a = 0.5 + i * 2.0 / n, b = 0.5 + j * 2.0 / n, c = k * 2.0 / n;
            const double w = 0.5 * (a + b + std::sqrt(4 * c * c + (a - b) * (a - b)));
            double v1 = c, v0 = w - b;
            if (k == 0) v1 = (i >= j) ? 0.0 : 1.0, v0 = (i >= j) ? 1.0 : 0.0;
            double ax = std::fabs(std::atan2(v1, v0) / kPi) * 8.0;  // 0..4
            double sy = (std::sqrt(w) - 1.0) * 6.0;
            ax = std::min(4.0, std::max(0.0, ax));
            sy = std::min(1.0, std::max(0.0, sy));
            int ia = static_cast<int>(ax);
            if (ia > 3) ia = 3;
            p[(i * n + j) * n + k] = TablePoint{ia, sy, ax - ia};
          }
    }
  };
  static const Grid grid;
  return grid.p[(i * kStretchGrid + j) * kStretchGrid + k];
}

template <class T>
inline void stretching_stiffness_grid(const T& C00, const T& C11, const T& C01, const double* table,
                                      T k[4], StiffnessWeights* wts) {
  const double top = kStretchGrid - 1;
  // Grid coordinates of (G00, G11, |G01|), clamped (constant outside the grid).
  T p[3] = {(0.5 * (C00 - 1.0) + 0.25) * double(kStretchGrid),
            (0.5 * (C11 - 1.0) + 0.25) * double(kStretchGrid),
            abs_value(0.5 * C01) * double(kStretchGrid)};
  int i0[3];
  T f[3];
  for (int d = 0; d < 3; ++d) {
    if (!(value(p[d]) > 0.0)) p[d] = T(0.0);  // also catches NaN
    if (value(p[d]) > top) p[d] = T(top);
    i0[d] = static_cast<int>(value(p[d]));
    if (i0[d] > kStretchGrid - 2) i0[d] = kStretchGrid - 2;
    f[d] = p[d] - double(i0[d]);
  }
  for (int c = 0; c < 4; ++c) k[c] = T(0.0);
  if (wts) std::fill(&wts->dk[0][0], &wts->dk[0][0] + 24, 0.0);
  for (int corner = 0; corner < 8; ++corner) {
    const int di = (corner >> 2) & 1, dj = (corner >> 1) & 1, dk = corner & 1;
    const T wc = (di ? f[0] : 1.0 - f[0]) * (dj ? f[1] : 1.0 - f[1]) * (dk ? f[2] : 1.0 - f[2]);
    const TablePoint& q = stretch_grid_point(i0[0] + di, i0[1] + dj, i0[2] + dk);
    const double w0 = 1.0 - q.s, w1 = q.s * (1.0 - q.fa), w2 = q.s * q.fa;
    const double* r1 = table + 4 * (1 + q.ia);
    const double* r2 = table + 4 * (2 + q.ia);
    for (int c = 0; c < 4; ++c) {
      const double val = w0 * table[c] + w1 * r1[c] + w2 * r2[c];
      if (!(val > 0.0)) continue;
      k[c] += wc * (2.0 * val);
      if (wts) {
        const double wcv = 2.0 * value(wc);
        wts->dk[0][c] += wcv * w0;
        wts->dk[1 + q.ia][c] += wcv * w1;
        wts->dk[2 + q.ia][c] += wcv * w2;
      }
    }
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
//   explicit (dt = 0): rho a |vn| vn n + drag a (vrel - vn n), at the start of the step (ArcSim);
//   integrated (dt > 0): the mean over the step of the same force on the face alone, carried by
//     its own mass sigma a (sigma: kg/m^2), whose relative velocity the force relaxes: the
//     normal part solves dvn/dt = -k |vn| vn, k = rho / sigma, so vn(t) = vn / (1 + k |vn| t)
//     and the mean force is the explicit one divided by 1 + k |vn| dt; the tangential part
//     decays as e^(-c t), c = drag / sigma, its mean force the explicit one times
//     (1 - e^(-c dt)) / (c dt). The impulse never exceeds what stops the relative motion, so
//     the wind cannot reverse it at any speed or step size; the two agree as dt -> 0.
template <class T>
inline V3<T> wind_force(const V3<T>& x0, const V3<T>& x1, const V3<T>& x2, const V3<T>& vrel,
                        double area, const T& air_density, const T& drag, const T& sigma,
                        double dt) {
  const V3<T> nr = cross(x1 - x0, x2 - x0);
  const T len = safe_sqrt(dot(nr, nr));
  if (!(value(len) > 0.0)) return V3<T>();  // collapsed triangle: no normal, no wind force
  const V3<T> n = nr * (1.0 / len);
  const T vn = dot(n, vrel);
  T pressure = air_density * (area * abs_value(vn) * vn);
  V3<T> tangential = (vrel - n * vn) * (drag * area);
  if (dt > 0.0) {
    pressure = pressure / (1.0 + air_density / sigma * abs_value(vn) * dt);
    tangential = tangential * decay_mean(drag / sigma * dt);
  }
  return n * pressure + tangential;
}

// The dihedral angle, its gradient g and the products of its Hessian H with two directions y, w
// (4 vertices each): one pass of Dual<2> through the gradient, seeded with y and w, since
// d(g . y)/dx = H y (H symmetric). Zero where the angle is undefined (dihedral_angle).
inline double dihedral_hessian_products(const V3<double> xs[4], const V3<double> ys[4],
                                        const V3<double> ws[4], V3<double> g[4], V3<double> Hy[4],
                                        V3<double> Hw[4]) {
  using D = Dual<2>;
  auto seeded = [](double x, double y, double w) {
    D r(x);
    r.d[0] = y, r.d[1] = w;
    return r;
  };
  V3<D> xd[4], gd[4];
  for (int a = 0; a < 4; ++a)
    xd[a] = V3<D>(seeded(xs[a].x, ys[a].x, ws[a].x), seeded(xs[a].y, ys[a].y, ws[a].y),
                  seeded(xs[a].z, ys[a].z, ws[a].z));
  const double theta = value(dihedral_angle(xd[0], xd[1], xd[2], xd[3], gd));
  for (int a = 0; a < 4; ++a) {
    g[a] = values(gd[a]);
    Hy[a] = V3<double>(gd[a].x.d[0], gd[a].y.d[0], gd[a].z.d[0]);
    Hw[a] = V3<double>(gd[a].x.d[1], gd[a].y.d[1], gd[a].z.d[1]);
  }
  return theta;
}

// The gradient of s = Y . f, f = wind_force(x0, x1, x2, vrel, area, rho, drag, sigma, dt), over
// the 15 inputs (positions, relative velocity, air density, drag, areal density): wind_force's
// steps backwards (a bar is ds/d of the quantity).
struct WindGradient {
  double x[9], vrel[3], rho, drag, sigma;
};

inline void wind_force_gradient(const V3<double>& x0, const V3<double>& x1, const V3<double>& x2,
                                const V3<double>& vrel, double area, double rho, double drag,
                                double sigma, double dt, const V3<double>& Y, WindGradient* o) {
  *o = WindGradient{};
  const V3<double> e1 = x1 - x0, e2 = x2 - x0;
  const V3<double> nr = cross(e1, e2);
  const double len = safe_sqrt(dot(nr, nr));
  if (!(len > 0.0)) return;  // collapsed triangle: no force, no gradient
  const V3<double> n = nr * (1.0 / len);
  const double vn = dot(n, vrel);
  const double a = std::fabs(vn), sign = vn < 0.0 ? -1.0 : 1.0;
  const V3<double> u = vrel - n * vn;  // tangential = u drag area (times the decay's mean)
  const double p0 = rho * (area * a * vn);
  double pressure = p0, p0_bar = dot(Y, n), a_bar = 0.0;
  double rho_bar = 0.0, drag_bar = dot(Y, u) * area, sigma_bar = 0.0;
  V3<double> u_bar = Y * (drag * area);
  if (dt > 0.0) {
    const double den = 1.0 + rho / sigma * a * dt;
    pressure = p0 / den;
    const double den_bar = -p0_bar * p0 / (den * den);
    p0_bar /= den;
    rho_bar += den_bar * a * dt / sigma;
    a_bar += den_bar * rho * dt / sigma;
    sigma_bar -= den_bar * rho * a * dt / (sigma * sigma);
    const double k = drag / sigma * dt, mean = decay_mean_value(k);
    const double k_bar = dot(Y, u) * (drag * area) * decay_mean_slope(k);
    u_bar = u_bar * mean;
    drag_bar = drag_bar * mean + k_bar * dt / sigma;
    sigma_bar -= k_bar * drag * dt / (sigma * sigma);
  }
  rho_bar += p0_bar * area * a * vn;
  a_bar += p0_bar * rho * area * vn;
  const double vn_bar = p0_bar * rho * area * a + a_bar * sign - dot(u_bar, n);
  const V3<double> n_bar = Y * pressure - u_bar * vn + vrel * vn_bar;
  const V3<double> vrel_bar = u_bar + n * vn_bar;
  const V3<double> nr_bar = (n_bar - n * dot(n, n_bar)) * (1.0 / len);
  const V3<double> e1_bar = cross(e2, nr_bar), e2_bar = cross(nr_bar, e1);
  const V3<double> x0_bar = (e1_bar + e2_bar) * -1.0;
  const V3<double> xb[3] = {x0_bar, e1_bar, e2_bar};
  for (int v = 0; v < 3; ++v)
    o->x[3 * v] = xb[v].x, o->x[3 * v + 1] = xb[v].y, o->x[3 * v + 2] = xb[v].z;
  o->vrel[0] = vrel_bar.x, o->vrel[1] = vrel_bar.y, o->vrel[2] = vrel_bar.z;
  o->rho = rho_bar, o->drag = drag_bar, o->sigma = sigma_bar;
}

}  // namespace diffcloth
