// Bending: dihedral-angle hinges, stiffness ke from the 3x5 bending tables of the two faces'
// materials (the smaller one), read at the angle at x or at the geometry positions, signed or
// not (cloth_model.h); c_e = dt (dt + d) with d the mean damping of the two faces. The adjoint
// takes the angle's Hessian times y and times w from one pass of two-direction dual numbers
// through its gradient, and the stiffness's slope in the angle from one of a single direction.
// clang-format off (this include must stay first)
#include "core/energies/no_avx512.h"  // first: applies to everything below
// clang-format on
#include <cstring>
#include <vector>

#include "core/cloth_model.h"
#include "core/energies/energy.h"

namespace diffcloth {
namespace {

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
inline T bend_per(const V3<T> xs[4], const HingeConst& h, const V ys[4], const V ws[4], double dt,
                  double c, T* theta, double* gy_v, double* gw_v, V g_v[4]) {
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

// The same per with its gradient over the hinge's 12 coordinates. With H the angle's Hessian,
// d(g.y)/dx = H y and d(g.w)/dx = H w (dihedral_hessian_products):
//   d per/dx = -coeff (dt ((g.y) g + (theta - theta0) H y) + c ((g.w) H y + (g.y) H w)).
inline double bend_per_gradient(const V xs[4], const HingeConst& h, const V ys[4], const V ws[4],
                                double dt, double c, double* theta, double* gy_v, double* gw_v,
                                V g_v[4], double grad[12]) {
  V Hy[4], Hw[4];
  *theta = dihedral_hessian_products(xs, ys, ws, g_v, Hy, Hw);
  double gy = 0.0, gw = 0.0;
  for (int a = 0; a < 4; ++a) gy += dotc(g_v[a], ys[a]), gw += dotc(g_v[a], ws[a]);
  *gy_v = gy, *gw_v = gw;
  const double bend = *theta - h.theta0;
  for (int a = 0; a < 4; ++a) {
    const V ga = (g_v[a] * gy + Hy[a] * bend) * dt + (Hy[a] * gw + Hw[a] * gy) * c;
    grad[3 * a] = -h.coeff * ga.x, grad[3 * a + 1] = -h.coeff * ga.y,
             grad[3 * a + 2] = -h.coeff * ga.z;
  }
  return (-h.coeff) * (dt * bend * gy + c * gy * gw);
}

// ke and its slope in the angle.
inline double hinge_stiffness_slope(double theta, const HingeConst& h, BendingWeights* w, int* side,
                                    double* slope) {
  const Dual<1> ke = hinge_stiffness(Dual<1>::variable(theta, 0), h, w, side);
  *slope = ke.d[0];
  return ke.v;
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

// The hinges of a material that bends.
int64_t elements(const ClothTopology& t, const StepParameters& p) {
  for (int64_t k = 0; k < 15 * p.num_materials; ++k)
    if (p.bending[k] != 0.0) return t.num_hinges;
  return 0;
}

void assemble(const AssemblyContext& ctx) {
  const ClothTopology& t = ctx.topo;
  const StepParameters& p = ctx.p;
  const double dt = p.dt;
  const double* v = ctx.v;
  assemble_elements<4>(ctx.pfor, t.num_hinges, t.hinges.data(), ctx.system.hinge_block.data(),
                       ctx.blocks, ctx.rhs, [&](int64_t h, double* K, double* r) {
                         const HingeConst hc = hinge_const(t, p, h);
                         const double c = dt * (position_lead(p) + hinge_damping(t, p, h));
                         double force[12];
                         const int64_t* vi = &t.hinges[4 * h];
                         bend_element(ctx.x, ctx.geometry, vi, hc, c, force, K);
                         element_rhs<4>(K, force, vi, v, dt, r);
                       });
}

void adjoint(const AdjointContext& ctx) {
  const StepGradients& g = ctx.g;
  const bool want_elastic_x = g.x != nullptr, want_geom = ctx.g_geometry != nullptr;
  const ClothTopology& t = ctx.topo;
  const StepParameters& p = ctx.p;
  const double dt = p.dt;
  // Hinges: s = ke per, its gradient over the 12 coordinates (bend_per_gradient), and over the
  // geometry positions' 12 when the table's angle is read there.
  struct HingeOut {
    double gx[12], gg[12], gv[12], dsdke, yJw;
    BendingWeights wts;
    int side;
  };
  map_elements<HingeOut>(
      ctx.pfor, t.num_hinges,
      [&](int64_t h, HingeOut& o) {
        const int64_t* vi = &t.hinges[4 * h];
        const HingeConst hc = hinge_const(t, p, h);
        const double c = dt * (position_lead(p) + hinge_damping(t, p, h));
        V xs[4], ys[4], ws[4], gu[4];
        for (int a = 0; a < 4; ++a)
          xs[a] = load3(ctx.x, vi[a]), ys[a] = load3(ctx.y, vi[a]), ws[a] = load3(ctx.w, vi[a]);
        double gy, gw, theta, per, ke;
        double dper[12];  // d per/dx, when the gradient with respect to x is wanted
        if (want_elastic_x)
          per = bend_per_gradient(xs, hc, ys, ws, dt, c, &theta, &gy, &gw, gu, dper);
        else
          per = bend_per(xs, hc, ys, ws, dt, c, &theta, &gy, &gw, gu);
        if (!ctx.lagged) {
          // ke depends on the angle at x: ds/dx = ke d per/dx + per ke'(theta) g.
          double slope;
          ke = hinge_stiffness_slope(theta, hc, &o.wts, &o.side, &slope);
          if (want_elastic_x)
            for (int a = 0; a < 4; ++a)
              for (int q = 0; q < 3; ++q)
                o.gx[3 * a + q] = ke * dper[3 * a + q] + per * slope * (&gu[a].x)[q];
        } else {
          // ke depends on the geometry positions only: s = ke(x_g) per(x).
          if (want_geom) {
            V xg[4], gg[4];
            for (int a = 0; a < 4; ++a) xg[a] = load3(ctx.geometry, vi[a]);
            const double look = dihedral_angle(xg[0], xg[1], xg[2], xg[3], gg);
            double slope;
            ke = hinge_stiffness_slope(look, hc, &o.wts, &o.side, &slope);
            for (int a = 0; a < 4; ++a)
              for (int q = 0; q < 3; ++q) o.gg[3 * a + q] = per * slope * (&gg[a].x)[q];
          } else {
            ke = hinge_stiffness(hinge_angle(ctx.geometry, vi), hc, &o.wts, &o.side);
          }
          if (want_elastic_x)
            for (int k = 0; k < 12; ++k) o.gx[k] = ke * dper[k];
        }
        o.dsdke = per;
        o.yJw = -ke * hc.coeff * gy * gw;
        // c J y = -c ke coeff g (g . y): the gradient with respect to v.
        const double sv = -c * ke * hc.coeff * gy;
        for (int a = 0; a < 4; ++a)
          o.gv[3 * a] = gu[a].x * sv, o.gv[3 * a + 1] = gu[a].y * sv,
                   o.gv[3 * a + 2] = gu[a].z * sv;
      },
      [&](int64_t h, const HingeOut& o) {
        const int64_t* vi = &t.hinges[4 * h];
        add_to_vertices<4>(g.x, vi, o.gx);
        add_to_vertices<4>(ctx.lagged ? g.geometry_x : nullptr, vi, o.gg);
        add_to_vertices<4>(g.v, vi, o.gv);
        if (g.bending && o.wts.positive) {
          double* gb = g.bending + 15 * t.hinge_material[2 * h + o.side];
          for (int e = 0; e < 4; ++e) gb[o.wts.entry[e]] += o.wts.weight[e] * o.dsdke;
        }
        if (g.damping) {
          g.damping[t.hinge_material[2 * h]] += 0.5 * dt * o.yJw;
          g.damping[t.hinge_material[2 * h + 1]] += 0.5 * dt * o.yJw;
        }
      });
}

}  // namespace

const Energy bending_energy{"bending", elements, assemble, adjoint};

}  // namespace diffcloth
