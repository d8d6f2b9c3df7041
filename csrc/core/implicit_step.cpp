#include "core/implicit_step.h"

#include <algorithm>
#include <chrono>
#include <cstring>
#include <stdexcept>

#include "core/cloth_model.h"
#include "core/dual.h"
#include "core/proximity.h"
#include "core/vec3.h"

namespace diffcloth {

namespace {

using V = V3<double>;

inline V load3(const double* p, int64_t i) { return V(p[3 * i], p[3 * i + 1], p[3 * i + 2]); }
inline void add3(double* p, int64_t i, const V& a) {
  p[3 * i] += a.x, p[3 * i + 1] += a.y, p[3 * i + 2] += a.z;
}
// The 12 coordinates of four vertices as dual variables 0..11 (offset: 12 for 12..23).
template <int N>
inline void load_dual(const double* p, const int64_t* idx, int count, int offset, V3<Dual<N>>* out) {
  for (int a = 0; a < count; ++a)
    out[a] = V3<Dual<N>>(Dual<N>::variable(p[3 * idx[a]], offset + 3 * a),
                         Dual<N>::variable(p[3 * idx[a] + 1], offset + 3 * a + 1),
                         Dual<N>::variable(p[3 * idx[a] + 2], offset + 3 * a + 2));
}

// The positions the geometry-dependent data is read at (wind normals, bending-table angle).
inline const double* geometry_of(const StepParameters& p, const double* x) {
  return p.geometry_x ? p.geometry_x : x;
}

// ---------------------------------------------------------------------------------------------
// Stretching: the face's deformation gradient columns x_u, x_v, Green strain, stiffness.
template <class T>
struct StretchState {
  V3<T> xu, xv;
  T G00, G11, G01;
  T k[4];
};

template <class T>
inline void stretch_state(const V3<T>& xu, const V3<T>& xv, const double* table, bool grid,
                          StretchState<T>* s, StiffnessWeights* w) {
  s->xu = xu, s->xv = xv;
  const T C00 = dot(xu, xu), C11 = dot(xv, xv), C01 = dot(xu, xv);
  s->G00 = 0.5 * (C00 - 1.0);
  s->G11 = 0.5 * (C11 - 1.0);
  s->G01 = 0.5 * C01;
  if (grid)
    stretching_stiffness_grid(C00, C11, C01, table, s->k, w);
  else
    stretching_stiffness(C00, C11, C01, table, s->k, w);
}

// Face force (9) and local matrix -c J (81) for the forward.
void stretch_element(const double du[3], const double dv[3], double area, const V& xu,
                     const V& xv, const double* table, bool grid, double c, double f[9],
                     double K[81]) {
  StretchState<double> s;
  stretch_state(xu, xv, table, grid, &s, nullptr);
  const double* k = s.k;
  const double G00p = std::max(s.G00, 0.0), G11p = std::max(s.G11, 0.0);
  for (int a = 0; a < 3; ++a) {
    const V fa = xu * (-area * (k[0] * s.G00 + k[1] * s.G11) * du[a]) +
                 xv * (-area * (k[2] * s.G11 + k[1] * s.G00) * dv[a]) +
                 (xv * du[a] + xu * dv[a]) * (-area * k[3] * s.G01);
    f[3 * a] = fa.x, f[3 * a + 1] = fa.y, f[3 * a + 2] = fa.z;
  }
  // J_ab = -area (A_ab xu xu^T + B_ab xv xv^T + C_ab xu xv^T + D_ab xv xu^T + E_ab I).
  const double* pu = &xu.x;
  const double* pv = &xv.x;
  double uu[9], vv[9], uv[9];
  for (int r = 0; r < 3; ++r)
    for (int q = 0; q < 3; ++q) {
      uu[3 * r + q] = pu[r] * pu[q];
      vv[3 * r + q] = pv[r] * pv[q];
      uv[3 * r + q] = pu[r] * pv[q];
    }
  const double h3 = 0.5 * k[3];
  const double scale = c * area;  // the system takes -c J
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) {
      const double uu_ab = du[a] * du[b], vv_ab = dv[a] * dv[b];
      const double uv_ab = du[a] * dv[b], vu_ab = dv[a] * du[b];
      const double A = k[0] * uu_ab + h3 * vv_ab;
      const double B = k[2] * vv_ab + h3 * uu_ab;
      const double C = k[1] * uv_ab + h3 * vu_ab;  // xu xv^T
      const double D = k[1] * vu_ab + h3 * uv_ab;  // xv xu^T
      const double E = k[0] * G00p * uu_ab + k[2] * G11p * vv_ab +
                       k[1] * (G00p * vv_ab + G11p * uu_ab);
      for (int r = 0; r < 3; ++r)
        for (int q = 0; q < 3; ++q) {
          double J = A * uu[3 * r + q] + B * vv[3 * r + q] + C * uv[3 * r + q] +
                     D * uv[3 * q + r];
          if (r == q) J += E;
          K[(3 * a + r) * 9 + 3 * b + q] = scale * J;
        }
    }
}

// s = y^T (dt f + c J w) for a face, as a function of (x_u, x_v) (and the stiffness through
// them). Also returns ds/dk (per stiffness component, at fixed strain) and y^T J w.
template <class T>
inline T stretch_adjoint(const StretchState<T>& s, const V& Yu, const V& Yv, const V& Wu,
                         const V& Wv, double area, double dt, double c, double dsdk[4],
                         double* yJw) {
  const T G00p = value(s.G00) > 0.0 ? s.G00 : T(0.0);
  const T G11p = value(s.G11) > 0.0 ? s.G11 : T(0.0);
  const T uYu = dotc(s.xu, Yu), vYv = dotc(s.xv, Yv), vYu = dotc(s.xv, Yu), uYv = dotc(s.xu, Yv);
  const T uWu = dotc(s.xu, Wu), vWv = dotc(s.xv, Wv), vWu = dotc(s.xv, Wu), uWv = dotc(s.xu, Wv);
  const double YuWu = dot(Yu, Wu), YvWv = dot(Yv, Wv);
  // Per stiffness component: (y^T f_j, y^T J_j w), each times -area.
  T sf[4], sj[4];
  sf[0] = s.G00 * uYu;
  sf[1] = s.G00 * vYv + s.G11 * uYu;
  sf[2] = s.G11 * vYv;
  sf[3] = s.G01 * (vYu + uYv);
  sj[0] = uYu * uWu + G00p * YuWu;
  sj[1] = uYu * vWv + vYv * uWu + G00p * YvWv + G11p * YuWu;
  sj[2] = vYv * vWv + G11p * YvWv;
  sj[3] = 0.5 * (vYu + uYv) * (vWu + uWv);
  T total(0.0);
  double jw = 0.0;
  for (int j = 0; j < 4; ++j) {
    const T per = (-area) * (dt * sf[j] + c * sj[j]);
    dsdk[j] = value(per);
    jw += value(s.k[j]) * (-area) * value(sj[j]);
    total += s.k[j] * per;
  }
  if (yJw) *yJw = jw;
  return total;
}

// ---------------------------------------------------------------------------------------------
// Bending.
struct HingeConst {
  double coeff, kappa, bias, theta0;
  const double* tableA;
  const double* tableB;
  bool signed_angle;
};

// ke (min over the two sides) at the angle `theta` of the lookup. The paper's code reads the
// table at ArcSim's signed angle, which is minus this one, clamped at zero curvature.
template <class T>
inline T hinge_stiffness(const T& theta, const HingeConst& h, BendingWeights* w, int* side) {
  const T kidx = h.signed_angle ? (-theta) * h.kappa : abs_value(theta) * h.kappa;
  BendingWeights wa, wb;
  const T keA = bending_stiffness(kidx, h.bias, h.tableA, &wa);
  if (h.tableB == h.tableA) {
    if (w) *w = wa;
    if (side) *side = 0;
    return keA;
  }
  const T keB = bending_stiffness(kidx, h.bias, h.tableB, &wb);
  const bool useA = value(keA) <= value(keB);
  if (w) *w = useA ? wa : wb;
  if (side) *side = useA ? 0 : 1;
  return useA ? keA : keB;
}

inline double hinge_angle(const double* x, const int64_t* idx) {
  V xs[4];
  for (int a = 0; a < 4; ++a) xs[a] = load3(x, idx[a]);
  return dihedral_angle(xs[0], xs[1], xs[2], xs[3], static_cast<V*>(nullptr));
}

void bend_element(const double* x, const double* gx, const int64_t* idx, const HingeConst& h,
                  double c, double f[12], double K[144]) {
  V xs[4];
  for (int a = 0; a < 4; ++a) xs[a] = load3(x, idx[a]);
  V g[4];
  const double theta = dihedral_angle(xs[0], xs[1], xs[2], xs[3], g);
  const double look = gx == x ? theta : hinge_angle(gx, idx);
  const double ke = hinge_stiffness(look, h, nullptr, nullptr);
  const double fs = -ke * h.coeff * (theta - h.theta0);
  const double js = -ke * h.coeff;
  for (int a = 0; a < 4; ++a) {
    f[3 * a] = fs * g[a].x, f[3 * a + 1] = fs * g[a].y, f[3 * a + 2] = fs * g[a].z;
  }
  for (int a = 0; a < 12; ++a)
    for (int b = 0; b < 12; ++b) {
      const double ga = (&g[a / 3].x)[a % 3], gb = (&g[b / 3].x)[b % 3];
      K[a * 12 + b] = -c * js * ga * gb;
    }
}

// per = -coeff (dt (theta - theta0) g.y + c (g.y)(g.w)) as a function of the positions; the
// hinge's s = y^T (dt f + c J w) is ke * per. Also g.y, g.w and the unit gradient g.
template <class T>
inline T bend_per(const V3<T> xs[4], const HingeConst& h, const V ys[4], const V ws[4],
                  double dt, double c, T* theta, double* gy_v, double* gw_v, V g_v[4]) {
  V3<T> g[4];
  *theta = dihedral_angle(xs[0], xs[1], xs[2], xs[3], g);
  T gy(0.0), gw(0.0);
  for (int a = 0; a < 4; ++a) {
    gy += dotc(g[a], ys[a]);
    gw += dotc(g[a], ws[a]);
    g_v[a] = values(g[a]);
  }
  *gy_v = value(gy), *gw_v = value(gw);
  return (-h.coeff) * (dt * (*theta - h.theta0) * gy + c * gy * gw);
}

HingeConst hinge_const(const ClothTopology& t, const StepParameters& p, int64_t h) {
  HingeConst hc;
  hc.coeff = t.hinge_coeff[h];
  hc.kappa = t.hinge_kappa[h];
  hc.bias = t.hinge_bias[h];
  hc.theta0 = t.hinge_theta0[h];
  hc.tableA = p.bending + 15 * t.hinge_material[2 * h];
  hc.tableB = p.bending + 15 * t.hinge_material[2 * h + 1];
  hc.signed_angle = p.bending_signed;
  return hc;
}

double hinge_damping(const ClothTopology& t, const StepParameters& p, int64_t h) {
  return 0.5 * (p.damping[t.hinge_material[2 * h]] + p.damping[t.hinge_material[2 * h + 1]]);
}

// ---------------------------------------------------------------------------------------------
// Proximity: one-sided cubic penalty (IneqCon::energy) and friction (IneqCon::friction).
struct ProximityTerm {
  ProximityGeometry<double> geo;
  double g = 0, hh = 0;  // dE/dd and d^2E/dd^2
  bool active = false;
};

ProximityTerm proximity_term(const StepParameters& p, const double* x, int64_t c) {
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

// ---------------------------------------------------------------------------------------------
// Assembly of A (block storage) and b.
struct System {
  std::vector<double> blocks;  // 9 per block
  std::vector<double> rhs;     // 3n
  std::vector<double> mass;    // n
};

void vertex_masses(const ClothTopology& t, const StepParameters& p, std::vector<double>* m) {
  m->assign(t.num_vertices, 0.0);
  for (int64_t f = 0; f < t.num_faces; ++f) {
    const double mf = p.density[t.face_material[f]] * t.face_area[f] / 3.0;
    for (int a = 0; a < 3; ++a) (*m)[t.faces[3 * f + a]] += mf;
  }
}

void face_strain_inputs(const ClothTopology& t, const double* x, int64_t f, V* xu, V* xv) {
  const double* du = &t.face_du[3 * f];
  const double* dv = &t.face_dv[3 * f];
  *xu = V(), *xv = V();
  for (int a = 0; a < 3; ++a) {
    const V xa = load3(x, t.faces[3 * f + a]);
    *xu = *xu + xa * du[a];
    *xv = *xv + xa * dv[a];
  }
}

// Adds the symmetric 3x3 matrix s * M to the block of vertices (i, j).
void add_block(const SystemPattern& sp, double* B, int64_t i, int64_t j, const double M[9],
               double s) {
  const int64_t b = sp.pattern->block(i, j);
  if (b < 0) throw std::logic_error("proximity pair missing from the system pattern");
  double* dst = B + 9 * b;
  for (int k = 0; k < 9; ++k) dst[k] += s * M[k];
}

void assemble(const ClothTopology& t, const SystemPattern& sp, const StepParameters& p,
              const double* x, const double* v, System* sys, const ParallelFor& pfor) {
  const int64_t n = t.num_vertices;
  const double dt = p.dt;
  const double* gx = geometry_of(p, x);
  vertex_masses(t, p, &sys->mass);
  sys->blocks.assign(9 * sp.pattern->num_blocks(), 0.0);
  sys->rhs.assign(3 * n, 0.0);
  double* B = sys->blocks.data();
  double* b = sys->rhs.data();

  // Per-element local contributions in parallel, scattered serially.
  std::vector<double> fK(81 * t.num_faces), fr(9 * t.num_faces);
  const bool wind = p.wind_density != 0.0 || p.wind_drag != 0.0;
  pfor(t.num_faces, [&](int64_t begin, int64_t end) {
    for (int64_t f = begin; f < end; ++f) {
      V xu, xv;
      face_strain_inputs(t, x, f, &xu, &xv);
      const int64_t mat = t.face_material[f];
      const double c = dt * (dt + p.damping[mat]);
      double force[9];
      double* K = &fK[81 * f];
      stretch_element(&t.face_du[3 * f], &t.face_dv[3 * f], t.face_area[f], xu, xv,
                      p.stretching + 24 * mat, p.stretching_grid, c, force, K);
      // r = dt f + c J v = dt f - K v
      const int64_t* vi = &t.faces[3 * f];
      double* r = &fr[9 * f];
      for (int a = 0; a < 9; ++a) {
        double Kv = 0.0;
        for (int bb = 0; bb < 9; ++bb) Kv += K[9 * a + bb] * v[3 * vi[bb / 3] + bb % 3];
        r[a] = dt * force[a] - Kv;
      }
      if (wind) {
        const V x0 = load3(gx, vi[0]), x1 = load3(gx, vi[1]), x2 = load3(gx, vi[2]);
        const V vmean = (load3(v, vi[0]) + load3(v, vi[1]) + load3(v, vi[2])) * (1.0 / 3.0);
        const V vrel = V(p.wind_velocity[0], p.wind_velocity[1], p.wind_velocity[2]) - vmean;
        const V fw = wind_force(x0, x1, x2, vrel, t.face_area[f], p.wind_density, p.wind_drag,
                                (V*)nullptr, (V*)nullptr) *
                     (dt / 3.0);
        for (int a = 0; a < 3; ++a) r[3 * a] += fw.x, r[3 * a + 1] += fw.y, r[3 * a + 2] += fw.z;
      }
    }
  });
  std::vector<double> hK(144 * t.num_hinges), hr(12 * t.num_hinges);
  pfor(t.num_hinges, [&](int64_t begin, int64_t end) {
    for (int64_t h = begin; h < end; ++h) {
      const HingeConst hc = hinge_const(t, p, h);
      const double c = dt * (dt + hinge_damping(t, p, h));
      double force[12];
      double* K = &hK[144 * h];
      const int64_t* vi = &t.hinges[4 * h];
      bend_element(x, gx, vi, hc, c, force, K);
      double* r = &hr[12 * h];
      for (int a = 0; a < 12; ++a) {
        double Kv = 0.0;
        for (int bb = 0; bb < 12; ++bb) Kv += K[12 * a + bb] * v[3 * vi[bb / 3] + bb % 3];
        r[a] = dt * force[a] - Kv;
      }
    }
  });

  auto scatter = [&](int nv, const int64_t* vi, const int64_t* blk, const double* K,
                     const double* r) {
    const int nd = 3 * nv;
    for (int a = 0; a < nv; ++a) {
      for (int q = 0; q < 3; ++q) b[3 * vi[a] + q] += r[3 * a + q];
      for (int c = 0; c < nv; ++c) {
        const int64_t bi = blk[a * nv + c];
        if (bi < 0) continue;
        double* dst = B + 9 * bi;
        for (int rr = 0; rr < 3; ++rr)
          for (int q = 0; q < 3; ++q) dst[3 * rr + q] += K[(3 * a + rr) * nd + 3 * c + q];
      }
    }
  };
  for (int64_t f = 0; f < t.num_faces; ++f)
    scatter(3, &t.faces[3 * f], &sp.face_block[9 * f], &fK[81 * f], &fr[9 * f]);
  for (int64_t h = 0; h < t.num_hinges; ++h)
    scatter(4, &t.hinges[4 * h], &sp.hinge_block[16 * h], &hK[144 * h], &hr[12 * h]);

  for (int64_t i = 0; i < n; ++i) {
    double* dst = B + 9 * sp.diag_block[i];
    const double m = sys->mass[i];
    dst[0] += m, dst[4] += m, dst[8] += m;
    for (int q = 0; q < 3; ++q) {
      double f = m * p.gravity[q];
      if (p.external_force) f += p.external_force[3 * i + q];
      b[3 * i + q] += dt * f;
    }
  }
  // Handles: springs to the targets, E = kh/2 |x - target|^2, implicit (ArcSim's EqCon in
  // add_constraint_forces): A += dt^2 kh I, b += dt (f + dt J v).
  const double kh = p.handle_stiffness;
  const double kv = p.handle_velocity ? dt * dt * kh : 0.0;
  for (int64_t k = 0; k < p.num_handles; ++k) {
    const int64_t i = p.handle_nodes[k];
    double* dst = B + 9 * sp.diag_block[i];
    dst[0] += dt * dt * kh, dst[4] += dt * dt * kh, dst[8] += dt * dt * kh;
    for (int q = 0; q < 3; ++q)
      b[3 * i + q] += -dt * kh * (x[3 * i + q] - p.handle_targets[3 * k + q]) - kv * v[3 * i + q];
  }
  // Proximity: penalty (A += dt^2 h grad grad^T, b -= dt (g + dt h grad.v) grad) and friction
  // (b += dt f, A += dt w_i w_j (f/v) T), ArcSim's add_constraint_forces/add_friction_forces.
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const ProximityTerm term = proximity_term(p, x, c);
    if (!term.active) continue;
    const int64_t* vi = p.proximity_verts + 4 * c;
    const V& nrm = term.geo.n;
    const double* w = term.geo.w;
    double vdg = 0;
    for (int a = 0; a < 4; ++a) vdg += w[a] * dot(nrm, load3(v, vi[a]));
    const double nn[9] = {nrm.x * nrm.x, nrm.x * nrm.y, nrm.x * nrm.z, nrm.y * nrm.x, nrm.y * nrm.y,
                          nrm.y * nrm.z, nrm.z * nrm.x, nrm.z * nrm.y, nrm.z * nrm.z};
    for (int a = 0; a < 4; ++a) {
      add3(b, vi[a], nrm * (-dt * (term.g + dt * term.hh * vdg) * w[a]));
      for (int c2 = 0; c2 < 4; ++c2)
        if (vi[a] <= vi[c2]) add_block(sp, B, vi[a], vi[c2], nn, dt * dt * term.hh * w[a] * w[c2]);
    }
    if (!(p.friction > 0)) continue;
    V vrel;
    double inv_mass = 0;
    for (int a = 0; a < 4; ++a) {
      vrel = vrel + load3(v, vi[a]) * w[a];
      inv_mass += w[a] * w[a] / sys->mass[vi[a]];
    }
    const V tv = vrel - nrm * dot(nrm, vrel);
    const double vt = std::sqrt(dot(tv, tv));
    const double cap = 1.0 / (dt * inv_mass);
    const double fbv = vt > 0 ? std::min(p.friction * (-term.g) / vt, cap) : cap;
    const double T[9] = {1 - nn[0], -nn[1], -nn[2], -nn[3], 1 - nn[4], -nn[5], -nn[6], -nn[7], 1 - nn[8]};
    for (int a = 0; a < 4; ++a) {
      add3(b, vi[a], tv * (-dt * w[a] * fbv));
      for (int c2 = 0; c2 < 4; ++c2)
        if (vi[a] <= vi[c2]) add_block(sp, B, vi[a], vi[c2], T, dt * w[a] * w[c2] * fbv);
    }
  }
}

// ArcSim's project_outside: pairs closer than the projection thickness move apart along their
// normal, mass-weighted; a vertex in several pairs takes their average weighted by |dx|^2.
// The pieces (one per such pair: its four displacements) and, per vertex, sum |dx|^2 (wsum)
// and sum |dx|^2 dx (num, 3n).
struct ProjectionPiece {
  int64_t c;
  V dx[4];
};

void projection_pieces(const StepParameters& p, const double* x, const std::vector<double>& mass,
                       std::vector<ProjectionPiece>* pieces, std::vector<double>* wsum,
                       std::vector<double>* num) {
  const size_t n = mass.size();
  wsum->assign(n, 0.0);
  num->assign(3 * n, 0.0);
  pieces->clear();
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const ProximityTerm term = proximity_term(p, x, c);
    const double d = term.geo.d - p.projection_thickness;
    if (!term.geo.ok || !(d < 0)) continue;
    const int64_t* vi = p.proximity_verts + 4 * c;
    double inv_mass = 0;
    for (int a = 0; a < 4; ++a) inv_mass += term.geo.w[a] * term.geo.w[a] / mass[vi[a]];
    ProjectionPiece pc;
    pc.c = c;
    for (int a = 0; a < 4; ++a) {
      pc.dx[a] = term.geo.n * (-(term.geo.w[a] / mass[vi[a]]) / inv_mass * d);
      const double wn = dot(pc.dx[a], pc.dx[a]);
      (*wsum)[vi[a]] += wn;
      add3(num->data(), vi[a], pc.dx[a] * wn);
    }
    pieces->push_back(pc);
  }
}

// Adds the projection's displacement to `delta` (3n).
void projection(const StepParameters& p, const double* x, const std::vector<double>& mass,
                double* delta) {
  if (p.num_proximity == 0) return;
  std::vector<ProjectionPiece> pieces;
  std::vector<double> wsum, num;
  projection_pieces(p, x, mass, &pieces, &wsum, &num);
  if (pieces.empty()) return;
  for (size_t i = 0; i < wsum.size(); ++i)
    if (wsum[i] > 0)
      for (int q = 0; q < 3; ++q) delta[3 * i + q] += num[3 * i + q] / wsum[i];
}

std::shared_ptr<const SystemPattern> system_for(const ClothTopology& t, const StepParameters& p) {
  std::vector<std::pair<int64_t, int64_t>> extra;
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const int64_t* vi = p.proximity_verts + 4 * c;
    for (int a = 0; a < 4; ++a)
      for (int b = a + 1; b < 4; ++b) extra.emplace_back(std::min(vi[a], vi[b]), std::max(vi[a], vi[b]));
  }
  return t.system_with(extra);
}

std::shared_ptr<CholeskyFactor> factor_system(const SystemPattern& sp, const System& sys,
                                              int num_threads) {
  std::vector<double> values(sp.pattern->entry_source().size());
  sp.pattern->to_csc(sys.blocks.data(), values.data());
  return sp.solver->factorize(values.data(), num_threads);
}

void build_system_pattern(const ClothTopology& t,
                          const std::vector<std::pair<int64_t, int64_t>>& extra, bool quick,
                          SystemPattern* sp) {
  std::vector<std::pair<int64_t, int64_t>> pairs;
  pairs.reserve(3 * t.num_faces + 6 * t.num_hinges + extra.size());
  for (int64_t f = 0; f < t.num_faces; ++f)
    for (int a = 0; a < 3; ++a)
      for (int c = a + 1; c < 3; ++c) pairs.emplace_back(t.faces[3 * f + a], t.faces[3 * f + c]);
  for (int64_t h = 0; h < t.num_hinges; ++h)
    for (int a = 0; a < 4; ++a)
      for (int c = a + 1; c < 4; ++c) pairs.emplace_back(t.hinges[4 * h + a], t.hinges[4 * h + c]);
  pairs.insert(pairs.end(), extra.begin(), extra.end());
  sp->pattern = std::make_unique<BlockPattern>(t.num_vertices, pairs);
  const BlockPattern& pat = *sp->pattern;
  auto local_blocks = [&](int nv, const int64_t* vi, int64_t* out) {
    for (int a = 0; a < nv; ++a)
      for (int c = 0; c < nv; ++c) out[a * nv + c] = vi[a] <= vi[c] ? pat.block(vi[a], vi[c]) : -1;
  };
  sp->face_block.resize(9 * t.num_faces);
  for (int64_t f = 0; f < t.num_faces; ++f) local_blocks(3, &t.faces[3 * f], &sp->face_block[9 * f]);
  sp->hinge_block.resize(16 * t.num_hinges);
  for (int64_t h = 0; h < t.num_hinges; ++h)
    local_blocks(4, &t.hinges[4 * h], &sp->hinge_block[16 * h]);
  sp->diag_block.resize(t.num_vertices);
  for (int64_t i = 0; i < t.num_vertices; ++i) sp->diag_block[i] = pat.block(i, i);
  sp->solver = std::make_shared<CholmodSolver>(static_cast<int>(3 * t.num_vertices),
                                               pat.col_ptr(), pat.row_index(), quick);
}

}  // namespace

// ---------------------------------------------------------------------------------------------
void ClothTopology::finalize() { build_system_pattern(*this, {}, false, &system); }

std::shared_ptr<const SystemPattern> ClothTopology::system_with(
    const std::vector<std::pair<int64_t, int64_t>>& extra_pairs) const {
  std::vector<std::pair<int64_t, int64_t>> missing;
  for (const auto& pr : extra_pairs)
    if (system.pattern->block(pr.first, pr.second) < 0) missing.push_back(pr);
  // A view of the mesh's own pattern (not owned: the topology outlives its steps).
  if (missing.empty()) return std::shared_ptr<const SystemPattern>(&system, [](const SystemPattern*) {});
  std::sort(missing.begin(), missing.end());
  missing.erase(std::unique(missing.begin(), missing.end()), missing.end());
  std::lock_guard<std::mutex> lock(cache_mutex_);
  if (cached_system_ && cached_extra_ == missing) return cached_system_;
  auto sp = std::make_shared<SystemPattern>();
  build_system_pattern(*this, missing, true, sp.get());
  cached_extra_ = missing;
  cached_system_ = sp;
  return sp;
}

void implicit_step_forward(const ClothTopology& t, const StepParameters& p, const double* x,
                           const double* v, double* x_new, double* v_new,
                           std::shared_ptr<CholeskyFactor>* factor_out, const ParallelFor& pfor) {
  const auto sp = system_for(t, p);
  System sys;
  assemble(t, *sp, p, x, v, &sys, pfor);
  std::shared_ptr<CholeskyFactor> L = factor_system(*sp, sys, p.num_threads);
  const int64_t nd = 3 * t.num_vertices;
  std::vector<double> dv(nd), delta(nd, 0.0);
  L->solve(sys.rhs.data(), dv.data());
  projection(p, x, sys.mass, delta.data());
  for (int64_t k = 0; k < nd; ++k) {
    v_new[k] = v[k] + dv[k];
    x_new[k] = x[k] + delta[k] + p.dt * v_new[k];
  }
  if (factor_out) *factor_out = std::move(L);
}

void implicit_step_backward(const ClothTopology& t, const StepParameters& p, const double* x,
                            const double* v, const double* v_new, const double* gx_new,
                            const double* gv_new, const CholeskyFactor* factor,
                            const StepGradients& g, const ParallelFor& pfor) {
  const int64_t n = t.num_vertices, nd = 3 * n;
  const double dt = p.dt;
  const double* gxp = geometry_of(p, x);
  const bool lagged = p.geometry_x != nullptr;
  // Where gradients with respect to the geometry positions go.
  double* g_geom = lagged ? g.geometry_x : g.x;
  std::vector<double> gdv(nd), y(nd), dv(nd), w(nd);
  for (int64_t k = 0; k < nd; ++k) {
    gdv[k] = gv_new[k] + dt * gx_new[k];
    dv[k] = v_new[k] - v[k];
    w[k] = v[k] + dv[k];
  }
  std::shared_ptr<CholeskyFactor> refactored;
  if (!factor) {
    const auto sp = system_for(t, p);
    System sys;
    assemble(t, *sp, p, x, v, &sys, pfor);
    refactored = factor_system(*sp, sys, p.num_threads);
    factor = refactored.get();
  }
  factor->solve(gdv.data(), y.data());

  // Direct dependence: x' = x + P(x) + dt (v + dv), v' = v + dv.
  if (g.x) for (int64_t k = 0; k < nd; ++k) g.x[k] = gx_new[k];
  if (g.v) for (int64_t k = 0; k < nd; ++k) g.v[k] = gdv[k];
  if (g.geometry_x) std::fill(g.geometry_x, g.geometry_x + nd, 0.0);
  const int64_t M = p.num_materials;
  if (g.density) std::fill(g.density, g.density + M, 0.0);
  if (g.stretching) std::fill(g.stretching, g.stretching + 24 * M, 0.0);
  if (g.bending) std::fill(g.bending, g.bending + 15 * M, 0.0);
  if (g.damping) std::fill(g.damping, g.damping + M, 0.0);
  if (g.gravity) std::fill(g.gravity, g.gravity + 3, 0.0);
  if (g.wind_velocity) std::fill(g.wind_velocity, g.wind_velocity + 3, 0.0);
  if (g.wind_density) *g.wind_density = 0.0;
  if (g.wind_drag) *g.wind_drag = 0.0;
  std::vector<double> mass;
  vertex_masses(t, p, &mass);
  std::vector<double> g_mass(n, 0.0);  // dL/d(vertex mass) from friction and projection

  // Mass, gravity: phi_i = dt m_i g - m_i dv_i.
  if (g.density) {
    for (int64_t f = 0; f < t.num_faces; ++f) {
      double s = 0.0;
      for (int a = 0; a < 3; ++a) {
        const int64_t i = t.faces[3 * f + a];
        for (int q = 0; q < 3; ++q) s += y[3 * i + q] * (dt * p.gravity[q] - dv[3 * i + q]);
      }
      g.density[t.face_material[f]] += s * t.face_area[f] / 3.0;
    }
  }
  if (g.gravity)
    for (int64_t i = 0; i < n; ++i)
      for (int q = 0; q < 3; ++q) g.gravity[q] += dt * mass[i] * y[3 * i + q];
  if (g.external_force) for (int64_t k = 0; k < nd; ++k) g.external_force[k] = dt * y[k];
  // Handles: phi_i = -dt kh (x_i - target) - dt^2 kh v'_i (without the velocity term:
  // -dt^2 kh dv_i, from A alone).
  const double kh = p.handle_stiffness;
  if (g.handle_stiffness) *g.handle_stiffness = 0.0;
  for (int64_t k = 0; k < p.num_handles; ++k) {
    const int64_t i = p.handle_nodes[k];
    for (int q = 0; q < 3; ++q) {
      const double yi = y[3 * i + q];
      if (g.x) g.x[3 * i + q] += -dt * kh * yi;
      if (g.v && p.handle_velocity) g.v[3 * i + q] += -dt * dt * kh * yi;
      if (g.handle_targets) g.handle_targets[3 * k + q] = dt * kh * yi;
      if (g.handle_stiffness)
        *g.handle_stiffness += yi * (-dt * (x[3 * i + q] - p.handle_targets[3 * k + q]) -
                                     dt * dt * (p.handle_velocity ? v_new : dv.data())[3 * i + q]);
    }
  }

  const bool want_elastic_x = g.x != nullptr;
  const bool want_geom = g_geom != nullptr;
  const bool wind = p.wind_density != 0.0 || p.wind_drag != 0.0 || g.wind_density || g.wind_drag;

  // Faces: stretching (dual numbers over x_u, x_v) and wind (over the geometry positions and
  // v_rel).
  struct FaceOut {
    double gx[9], gg[9], gv[9], dsdk[4], yJw, wind_vrel[3], wind_pd[2];
    StiffnessWeights wts;
  };
  std::vector<FaceOut> fo(t.num_faces);
  pfor(t.num_faces, [&](int64_t begin, int64_t end) {
    for (int64_t f = begin; f < end; ++f) {
      FaceOut& o = fo[f];
      std::memset(o.gx, 0, sizeof(o.gx));
      std::memset(o.gg, 0, sizeof(o.gg));
      const int64_t* vi = &t.faces[3 * f];
      const double* du = &t.face_du[3 * f];
      const double* dv_ = &t.face_dv[3 * f];
      const int64_t mat = t.face_material[f];
      const double c = dt * (dt + p.damping[mat]);
      const double area = t.face_area[f];
      V Yu, Yv, Wu, Wv, xu, xv;
      for (int a = 0; a < 3; ++a) {
        const V ya = load3(y.data(), vi[a]), wa = load3(w.data(), vi[a]);
        Yu = Yu + ya * du[a], Yv = Yv + ya * dv_[a];
        Wu = Wu + wa * du[a], Wv = Wv + wa * dv_[a];
      }
      face_strain_inputs(t, x, f, &xu, &xv);
      const double* table = p.stretching + 24 * mat;
      if (want_elastic_x) {
        using D = Dual<6>;
        V3<D> xuD(D::variable(xu.x, 0), D::variable(xu.y, 1), D::variable(xu.z, 2));
        V3<D> xvD(D::variable(xv.x, 3), D::variable(xv.y, 4), D::variable(xv.z, 5));
        StretchState<D> s;
        stretch_state(xuD, xvD, table, p.stretching_grid, &s, &o.wts);
        const D total = stretch_adjoint(s, Yu, Yv, Wu, Wv, area, dt, c, o.dsdk, &o.yJw);
        const V gu(total.d[0], total.d[1], total.d[2]);
        const V gvv(total.d[3], total.d[4], total.d[5]);
        for (int a = 0; a < 3; ++a) {
          const V ga = gu * du[a] + gvv * dv_[a];
          o.gx[3 * a] = ga.x, o.gx[3 * a + 1] = ga.y, o.gx[3 * a + 2] = ga.z;
        }
      } else {
        StretchState<double> s;
        stretch_state(xu, xv, table, p.stretching_grid, &s, &o.wts);
        stretch_adjoint(s, Yu, Yv, Wu, Wv, area, dt, c, o.dsdk, &o.yJw);
      }
      // c J y with respect to v, in closed form through W_u, W_v.
      {
        StretchState<double> s;
        stretch_state(xu, xv, table, p.stretching_grid, &s, nullptr);
        const double* k = s.k;
        const double G00p = std::max(s.G00, 0.0), G11p = std::max(s.G11, 0.0);
        const double uYu = dot(xu, Yu), vYv = dot(xv, Yv), cross_y = dot(xv, Yu) + dot(xu, Yv);
        const V gWu = (xu * (k[0] * uYu + k[1] * vYv) + Yu * (k[0] * G00p + k[1] * G11p) +
                       xv * (0.5 * k[3] * cross_y)) * (-area * c);
        const V gWv = (xv * (k[2] * vYv + k[1] * uYu) + Yv * (k[2] * G11p + k[1] * G00p) +
                       xu * (0.5 * k[3] * cross_y)) * (-area * c);
        for (int a = 0; a < 3; ++a) {
          const V ga = gWu * du[a] + gWv * dv_[a];
          o.gv[3 * a] = ga.x, o.gv[3 * a + 1] = ga.y, o.gv[3 * a + 2] = ga.z;
        }
      }
      o.wind_vrel[0] = o.wind_vrel[1] = o.wind_vrel[2] = 0.0;
      o.wind_pd[0] = o.wind_pd[1] = 0.0;
      if (wind) {
        using D = Dual<12>;
        V3<D> xs[3];
        load_dual<12>(gxp, vi, 3, 0, xs);
        const V vmean = (load3(v, vi[0]) + load3(v, vi[1]) + load3(v, vi[2])) * (1.0 / 3.0);
        const V vr = V(p.wind_velocity[0], p.wind_velocity[1], p.wind_velocity[2]) - vmean;
        V3<D> vrel(D::variable(vr.x, 9), D::variable(vr.y, 10), D::variable(vr.z, 11));
        V3<D> pp, dd;
        const V3<D> fw = wind_force(xs[0], xs[1], xs[2], vrel, area, p.wind_density, p.wind_drag, &pp, &dd);
        const V ysum = (load3(y.data(), vi[0]) + load3(y.data(), vi[1]) + load3(y.data(), vi[2])) * (dt / 3.0);
        const D s = dotc(fw, ysum);
        for (int k = 0; k < 9; ++k) o.gg[k] += s.d[k];
        for (int q = 0; q < 3; ++q) o.wind_vrel[q] = s.d[9 + q];
        o.wind_pd[0] = dot(values(pp), ysum);
        o.wind_pd[1] = dot(values(dd), ysum);
        for (int a = 0; a < 3; ++a)
          for (int q = 0; q < 3; ++q) o.gv[3 * a + q] -= o.wind_vrel[q] / 3.0;
      }
    }
  });
  for (int64_t f = 0; f < t.num_faces; ++f) {
    const FaceOut& o = fo[f];
    const int64_t* vi = &t.faces[3 * f];
    const int64_t mat = t.face_material[f];
    for (int a = 0; a < 3; ++a)
      for (int q = 0; q < 3; ++q) {
        if (g.x) g.x[3 * vi[a] + q] += o.gx[3 * a + q];
        if (g_geom) g_geom[3 * vi[a] + q] += o.gg[3 * a + q];
        if (g.v) g.v[3 * vi[a] + q] += o.gv[3 * a + q];
      }
    if (g.stretching) {
      double* gs = g.stretching + 24 * mat;
      for (int r = 0; r < 6; ++r)
        for (int c = 0; c < 4; ++c) gs[4 * r + c] += o.wts.dk[r][c] * o.dsdk[c];
    }
    if (g.damping) g.damping[mat] += dt * o.yJw;
    if (g.wind_velocity) for (int q = 0; q < 3; ++q) g.wind_velocity[q] += o.wind_vrel[q];
    if (g.wind_density) *g.wind_density += o.wind_pd[0];
    if (g.wind_drag) *g.wind_drag += o.wind_pd[1];
  }

  // Hinges: bending, dual numbers over the 12 coordinates (and over the geometry positions'
  // 12 when the table's angle is read there).
  struct HingeOut {
    double gx[12], gg[12], gv[12], dsdke, yJw;
    BendingWeights wts;
    int side;
  };
  std::vector<HingeOut> ho(t.num_hinges);
  pfor(t.num_hinges, [&](int64_t begin, int64_t end) {
    for (int64_t h = begin; h < end; ++h) {
      HingeOut& o = ho[h];
      std::memset(o.gx, 0, sizeof(o.gx));
      std::memset(o.gg, 0, sizeof(o.gg));
      const int64_t* vi = &t.hinges[4 * h];
      const HingeConst hc = hinge_const(t, p, h);
      const double c = dt * (dt + hinge_damping(t, p, h));
      V ys[4], ws[4], gu[4];
      for (int a = 0; a < 4; ++a) ys[a] = load3(y.data(), vi[a]), ws[a] = load3(w.data(), vi[a]);
      using D = Dual<12>;
      double gy, gw, ke;
      D per, theta;  // dual over x when its gradient is wanted, else constants
      if (want_elastic_x) {
        V3<D> xs[4];
        load_dual<12>(x, vi, 4, 0, xs);
        per = bend_per(xs, hc, ys, ws, dt, c, &theta, &gy, &gw, gu);
      } else {
        V xs[4];
        for (int a = 0; a < 4; ++a) xs[a] = load3(x, vi[a]);
        double th;
        per = D(bend_per(xs, hc, ys, ws, dt, c, &th, &gy, &gw, gu));
        theta = D(th);
      }
      if (!lagged) {
        // ke depends on the angle at x: s = ke(x) per(x).
        const D keD = hinge_stiffness(theta, hc, &o.wts, &o.side);
        const D s = keD * per;
        for (int k = 0; k < 12; ++k) o.gx[k] = s.d[k];
        ke = keD.v;
      } else {
        // ke depends on the geometry positions only: s = ke(x_g) per(x).
        if (want_geom) {
          V3<D> xg[4];
          load_dual<12>(gxp, vi, 4, 0, xg);
          const D look = dihedral_angle(xg[0], xg[1], xg[2], xg[3], static_cast<V3<D>*>(nullptr));
          const D keD = hinge_stiffness(look, hc, &o.wts, &o.side);
          ke = keD.v;
          for (int k = 0; k < 12; ++k) o.gg[k] = per.v * keD.d[k];
        } else {
          ke = hinge_stiffness(hinge_angle(gxp, vi), hc, &o.wts, &o.side);
        }
        for (int k = 0; k < 12; ++k) o.gx[k] = ke * per.d[k];
      }
      o.dsdke = per.v;
      o.yJw = -ke * hc.coeff * gy * gw;
      // c J y = -c ke coeff g (g . y): the gradient with respect to v.
      const double sv = -c * ke * hc.coeff * gy;
      for (int a = 0; a < 4; ++a)
        o.gv[3 * a] = gu[a].x * sv, o.gv[3 * a + 1] = gu[a].y * sv, o.gv[3 * a + 2] = gu[a].z * sv;
    }
  });
  for (int64_t h = 0; h < t.num_hinges; ++h) {
    const HingeOut& o = ho[h];
    const int64_t* vi = &t.hinges[4 * h];
    for (int a = 0; a < 4; ++a)
      for (int q = 0; q < 3; ++q) {
        if (g.x) g.x[3 * vi[a] + q] += o.gx[3 * a + q];
        if (lagged && g.geometry_x) g.geometry_x[3 * vi[a] + q] += o.gg[3 * a + q];
        if (g.v) g.v[3 * vi[a] + q] += o.gv[3 * a + q];
      }
    if (g.bending && o.wts.positive) {
      double* gb = g.bending + 15 * t.hinge_material[2 * h + o.side];
      for (int e = 0; e < 4; ++e) gb[o.wts.entry[e]] += o.wts.weight[e] * o.dsdke;
    }
    if (g.damping) {
      g.damping[t.hinge_material[2 * h]] += 0.5 * dt * o.yJw;
      g.damping[t.hinge_material[2 * h + 1]] += 0.5 * dt * o.yJw;
    }
  }

  // Proximity constraints (few: serial). Penalty: s = -dt g Y - dt^2 h Y W with
  // Y = sum w_k n . y_k, W = sum w_k n . v'_k; friction: s = -dt (f/v) (sum w y)^T T
  // (sum w v'); both differentiated through n, w and d with dual numbers.
  const double r = p.repulsion_thickness;
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const ProximityTerm term = proximity_term(p, x, c);
    if (!term.active) continue;
    const int64_t* vi = p.proximity_verts + 4 * c;
    const ProximityKind kind = static_cast<ProximityKind>(p.proximity_kind[c]);
    const double k = p.proximity_stiffness[c];
    {
      using D = Dual<12>;
      V3<D> X[4];
      load_dual<12>(x, vi, 4, 0, X);
      const ProximityGeometry<D> geo = proximity_geometry(kind, X);
      const D viol = r - geo.d;
      const D gD = (-k / (2 * r)) * viol * viol, hD = (k / r) * viol;
      D Y(0.0), W(0.0);
      for (int a = 0; a < 4; ++a) {
        Y += geo.w[a] * dotc(geo.n, load3(y.data(), vi[a]));
        W += geo.w[a] * dotc(geo.n, load3(w.data(), vi[a]));
      }
      const D s = (-dt) * gD * Y - (dt * dt) * hD * Y * W;
      if (g.x)
        for (int a = 0; a < 4; ++a)
          for (int q = 0; q < 3; ++q) g.x[3 * vi[a] + q] += s.d[3 * a + q];
      if (g.v)
        for (int a = 0; a < 4; ++a)
          add3(g.v, vi[a], term.geo.n * (-dt * dt * term.hh * Y.v * term.geo.w[a]));
    }
    if (!(p.friction > 0) || !(g.x || g.v || g.density)) continue;
    using D = Dual<24>;
    V3<D> X[4], Vs[4];
    load_dual<24>(x, vi, 4, 0, X);
    load_dual<24>(v, vi, 4, 12, Vs);
    const ProximityGeometry<D> geo = proximity_geometry(kind, X);
    const D viol = r - geo.d;
    const D fn = (k / (2 * r)) * viol * viol;
    V3<D> vrel, vnew, ysum;
    double inv_mass = 0;
    for (int a = 0; a < 4; ++a) {
      vrel = vrel + Vs[a] * geo.w[a];
      vnew = vnew + (Vs[a] + V3<D>(D(dv[3 * vi[a]]), D(dv[3 * vi[a] + 1]), D(dv[3 * vi[a] + 2]))) * geo.w[a];
      ysum = ysum + V3<D>(D(y[3 * vi[a]]), D(y[3 * vi[a] + 1]), D(y[3 * vi[a] + 2])) * geo.w[a];
      inv_mass += term.geo.w[a] * term.geo.w[a] / mass[vi[a]];
    }
    const V3<D> tv = vrel - geo.n * dot(geo.n, vrel);
    const D vt = safe_sqrt(dot(tv, tv));
    D invm(0.0);
    for (int a = 0; a < 4; ++a) invm += geo.w[a] * geo.w[a] * (1.0 / mass[vi[a]]);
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
        const double wa = term.geo.w[a], m = mass[vi[a]];
        g_mass[vi[a]] += (s.v / cap.v) * wa * wa / (dt * inv_mass * inv_mass * m * m);
      }
    }
  }

  // Projection: x' = x + P(x), P_i = sum_c |dx_ci|^2 dx_ci / sum_c |dx_ci|^2.
  if (p.num_proximity > 0 && (g.x || g.density)) {
    std::vector<ProjectionPiece> pieces;
    std::vector<double> wsum, num;
    projection_pieces(p, x, mass, &pieces, &wsum, &num);
    for (const ProjectionPiece& pc : pieces) {
      const int64_t* vi = p.proximity_verts + 4 * pc.c;
      // q_a = dL/d(dx_a) through the weighted average at vertex vi[a].
      V q[4];
      for (int a = 0; a < 4; ++a) {
        const double W = wsum[vi[a]];
        if (!(W > 0)) continue;
        const V gi = load3(gx_new, vi[a]), dx = pc.dx[a];
        const V avg = load3(num.data(), vi[a]) * (1.0 / W);
        q[a] = (gi * dot(dx, dx) + dx * (2 * dot(dx, gi)) - dx * (2 * dot(gi, avg))) * (1.0 / W);
      }
      using D = Dual<12>;
      V3<D> X[4];
      load_dual<12>(x, vi, 4, 0, X);
      const ProximityGeometry<D> geo =
          proximity_geometry(static_cast<ProximityKind>(p.proximity_kind[pc.c]), X);
      const D d = geo.d - p.projection_thickness;
      D invm(0.0);
      for (int a = 0; a < 4; ++a) invm += geo.w[a] * geo.w[a] * (1.0 / mass[vi[a]]);
      D s(0.0);
      for (int a = 0; a < 4; ++a) s += dotc(geo.n, q[a]) * (-(geo.w[a] * (1.0 / mass[vi[a]])) / invm * d);
      if (g.x)
        for (int a = 0; a < 4; ++a)
          for (int qd = 0; qd < 3; ++qd) g.x[3 * vi[a] + qd] += s.d[3 * a + qd];
      // Through the masses: dx_a = -n d w_a / (m_a invm), invm = sum_b w_b^2 / m_b.
      double wv[4], invm_v = 0;
      for (int a = 0; a < 4; ++a) wv[a] = geo.w[a].v, invm_v += wv[a] * wv[a] / mass[vi[a]];
      for (int a = 0; a < 4; ++a) {
        const double nq = dot(values(geo.n), q[a]) * (-d.v) * wv[a];
        g_mass[vi[a]] += nq * (-1.0 / (mass[vi[a]] * mass[vi[a]] * invm_v));
        for (int b2 = 0; b2 < 4; ++b2)
          g_mass[vi[b2]] += nq * (1.0 / mass[vi[a]]) * (wv[b2] * wv[b2] / (mass[vi[b2]] * mass[vi[b2]])) /
                            (invm_v * invm_v);
      }
    }
  }
  if (g.density)
    for (int64_t f = 0; f < t.num_faces; ++f) {
      double s = 0.0;
      for (int a = 0; a < 3; ++a) s += g_mass[t.faces[3 * f + a]];
      g.density[t.face_material[f]] += s * t.face_area[f] / 3.0;
    }
}

void implicit_step_profile(const ClothTopology& t, const StepParameters& p, const double* x,
                           const double* v, int repeats, double seconds[3],
                           const ParallelFor& pfor) {
  using clock = std::chrono::steady_clock;
  seconds[0] = seconds[1] = seconds[2] = 0.0;
  std::vector<double> dv(3 * t.num_vertices);
  const auto sp = system_for(t, p);
  for (int r = 0; r < repeats; ++r) {
    System sys;
    const auto t0 = clock::now();
    assemble(t, *sp, p, x, v, &sys, pfor);
    const auto t1 = clock::now();
    std::shared_ptr<CholeskyFactor> L = factor_system(*sp, sys, p.num_threads);
    const auto t2 = clock::now();
    L->solve(sys.rhs.data(), dv.data());
    const auto t3 = clock::now();
    seconds[0] += std::chrono::duration<double>(t1 - t0).count();
    seconds[1] += std::chrono::duration<double>(t2 - t1).count();
    seconds[2] += std::chrono::duration<double>(t3 - t2).count();
  }
  for (int k = 0; k < 3; ++k) seconds[k] /= repeats;
}

}  // namespace diffcloth
