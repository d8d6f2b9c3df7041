// Stretching: Green strain of each face, stiffness from the material's stretching table (or
// ArcSim's 30^3 cache of it), force and Gauss-Newton Jacobian as in ArcSim, c_e = dt (dt + d).
// The adjoint differentiates y^T (dt f + c J w) with dual numbers over the face's x_u, x_v.
// clang-format off (this include must stay first)
#include "core/energies/no_avx512.h"  // first: applies to everything below
// clang-format on
#include <algorithm>
#include <cstring>
#include <vector>

#include "core/cloth_model.h"
#include "core/energies/energy.h"

namespace diffcloth {
namespace {

// The face's deformation gradient columns x_u, x_v, Green strain, stiffness.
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
void stretch_element(const double du[3], const double dv[3], double area, const V& xu, const V& xv,
                     const double* table, bool grid, double c, double f[9], double K[81]) {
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
      const double E =
          k[0] * G00p * uu_ab + k[2] * G11p * vv_ab + k[1] * (G00p * vv_ab + G11p * uu_ab);
      for (int r = 0; r < 3; ++r)
        for (int q = 0; q < 3; ++q) {
          double J = A * uu[3 * r + q] + B * vv[3 * r + q] + C * uv[3 * r + q] + D * uv[3 * q + r];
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

// The faces.
int64_t elements(const ClothTopology& t, const StepParameters& p) { return t.num_faces; }

void assemble(const AssemblyContext& ctx) {
  const ClothTopology& t = ctx.topo;
  const StepParameters& p = ctx.p;
  const double dt = p.dt;
  const double* x = ctx.x;
  const double* v = ctx.v;
  assemble_elements<3>(ctx.pfor, t.num_faces, t.faces.data(), ctx.system.face_block.data(),
                       ctx.blocks, ctx.rhs, [&](int64_t f, double* K, double* r) {
                         V xu, xv;
                         face_strain_inputs(t, x, f, &xu, &xv);
                         const int64_t mat = t.face_material[f];
                         const double c = dt * (position_lead(p) + p.damping[mat]);
                         double force[9];
                         stretch_element(&t.face_du[3 * f], &t.face_dv[3 * f], t.face_area[f], xu,
                                         xv, p.stretching + 24 * mat, p.stretching_grid, c, force,
                                         K);
                         element_rhs<3>(K, force, &t.faces[3 * f], v, dt, r);
                       });
}

void adjoint(const AdjointContext& ctx) {
  const ClothTopology& t = ctx.topo;
  const StepParameters& p = ctx.p;
  const StepGradients& g = ctx.g;
  const double dt = p.dt;
  const bool want_elastic_x = g.x != nullptr;
  struct FaceOut {
    double gx[9], gv[9], dsdk[4], yJw;
    StiffnessWeights wts;
  };
  map_elements<FaceOut>(
      ctx.pfor, t.num_faces,
      [&](int64_t f, FaceOut& o) {
        const int64_t* vi = &t.faces[3 * f];
        const double* du = &t.face_du[3 * f];
        const double* dv_ = &t.face_dv[3 * f];
        const int64_t mat = t.face_material[f];
        const double c = dt * (position_lead(p) + p.damping[mat]);
        const double area = t.face_area[f];
        V Yu, Yv, Wu, Wv, xu, xv;
        for (int a = 0; a < 3; ++a) {
          const V ya = load3(ctx.y, vi[a]), wa = load3(ctx.w, vi[a]);
          Yu = Yu + ya * du[a], Yv = Yv + ya * dv_[a];
          Wu = Wu + wa * du[a], Wv = Wv + wa * dv_[a];
        }
        face_strain_inputs(t, ctx.x, f, &xu, &xv);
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
                         xv * (0.5 * k[3] * cross_y)) *
                        (-area * c);
          const V gWv = (xv * (k[2] * vYv + k[1] * uYu) + Yv * (k[2] * G11p + k[1] * G00p) +
                         xu * (0.5 * k[3] * cross_y)) *
                        (-area * c);
          for (int a = 0; a < 3; ++a) {
            const V ga = gWu * du[a] + gWv * dv_[a];
            o.gv[3 * a] = ga.x, o.gv[3 * a + 1] = ga.y, o.gv[3 * a + 2] = ga.z;
          }
        }
      },
      [&](int64_t f, const FaceOut& o) {
        const int64_t mat = t.face_material[f];
        add_to_vertices<3>(g.x, &t.faces[3 * f], o.gx);
        add_to_vertices<3>(g.v, &t.faces[3 * f], o.gv);
        if (g.stretching) {
          double* gs = g.stretching + 24 * mat;
          for (int r = 0; r < 6; ++r)
            for (int c = 0; c < 4; ++c) gs[4 * r + c] += o.wts.dk[r][c] * o.dsdk[c];
        }
        if (g.damping) g.damping[mat] += dt * o.yJw;
      });
}

}  // namespace

const Energy stretching_energy{"stretching", elements, assemble, adjoint};

}  // namespace diffcloth
