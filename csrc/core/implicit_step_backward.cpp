// The implicit step's backward (implicit_step.h): the linearized step's adjoint, a loop over the
// energies of core/energies/ (energy.h), and the Newton step's, by the implicit function theorem.
#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "core/anderson.h"
#include "core/contact.h"
#include "core/energies/energy.h"
#include "core/energies/projection.h"
#include "core/implicit_step.h"
#include "core/implicit_step_internal.h"

namespace diffcloth {

namespace {

using detail::Anderson;
using detail::assemble;
using detail::factor_blocks;
using detail::factor_system;
using detail::geometry_of;
using detail::kAndersonWindow;
using detail::norm_of;
using detail::Residual;
using detail::residual_at;
using detail::System;
using detail::system_for;
using detail::vertex_masses;

void run_adjoints(const AdjointContext& ctx) {
  int count = 0;
  const Energy* const* energies = step_energies(&count);
  for (int e = 0; e < count; ++e) energies[e]->adjoint(ctx);
}

// dL/d(density) from dL/d(vertex mass): m_i = sum over faces of density area / 3.
void add_density_gradient(const ClothTopology& t, const std::vector<double>& g_mass,
                          const StepGradients& g) {
  if (!g.density) return;
  for (int64_t f = 0; f < t.num_faces; ++f) {
    double s = 0.0;
    for (int a = 0; a < 3; ++a) s += g_mass[t.faces[3 * f + a]];
    g.density[t.face_material[f]] += s * t.face_area[f] / 3.0;
  }
}

constexpr int kMaxBackwardIterations = 500;

// The backward of the Newton step: the implicit function theorem at the root w of R. With
// -R(w) = phi(x_e, v, w - v) (the residual system, x_e = x + dt w), J_R = A' - dt dphi/dx_e, and
// dL/d(input) = y^T dphi/d(input) for J_R^T y = dL/dw.
void newton_backward(const ClothTopology& t, const StepParameters& p, const double* x,
                     const double* v, const double* w, const double* gx_new, const double* gv_new,
                     const StepFactor* factor, const StepGradients& g, const ParallelFor& pfor) {
  const int64_t n = t.num_vertices, nd = 3 * n;
  const double dt = p.dt;
  const auto sp = system_for(t, p);
  Residual res;
  residual_at(t, *sp, p, x, v, w, &res, pfor);
  StepParameters q = p;
  q.residual_mode = true;
  (void)factor;  // not kept by the forward: the preconditioner at the converged positions
  System ns;
  assemble(t, *sp, p, res.xe.data(), w, &ns, pfor);
  const std::shared_ptr<CholeskyFactor> precond = factor_system(t, p, *sp, ns, res.xe.data(), w);
  std::vector<double> gw(nd), dw(nd);
  for (int64_t k = 0; k < nd; ++k) gw[k] = gv_new[k] + dt * gx_new[k], dw[k] = w[k] - v[k];
  const bool lagged = p.geometry_x != nullptr;
  std::vector<double> g_mass(n, 0.0), scratch_mass(n, 0.0);
  // The adjoint context of the residual system (or, `start`, of the start positions).
  auto context = [&](const StepParameters& prm, const double* xpos, const std::vector<double>& y,
                     const StepGradients& gg, double* g_geometry, double* gm) {
    return AdjointContext{t,
                          prm,
                          xpos,
                          v,
                          geometry_of(prm, xpos),
                          lagged,
                          res.sys.mass.data(),
                          y.data(),
                          dw.data(),
                          w,
                          w,
                          gg,
                          g_geometry,
                          gm,
                          pfor};
  };
  // y^T dphi/dx_e (3n), the positions' part of J_R^T y (with the geometry when it is x_e).
  auto phi_x = [&](const std::vector<double>& y, std::vector<double>* out) {
    out->assign(nd, 0.0);
    std::fill(scratch_mass.begin(), scratch_mass.end(), 0.0);
    StepGradients gx;
    gx.x = out->data();
    run_adjoints(
        context(q, res.xe.data(), y, gx, lagged ? nullptr : out->data(), scratch_mass.data()));
  };
  // The fixed-point iteration y <- y + P^-1 (gw - J_R^T y), P the preconditioner,
  // accelerated as the forward's (for a linear map, Anderson's method is GMRES).
  std::vector<double> y(nd, 0.0), r = gw, corr(nd), Ay(nd), px;
  const double target = 1e-13 * norm_of(gw);
  double rnorm = norm_of(r);
  Anderson accel(kAndersonWindow);
  for (int it = 0; rnorm > target; ++it) {
    if (it == kMaxBackwardIterations || !std::isfinite(rnorm))
      throw std::runtime_error(
          "the backward of the Newton step did not converge (relative residual " +
          std::to_string(rnorm / norm_of(gw)) + " after " + std::to_string(kMaxBackwardIterations) +
          " iterations): the step's iteration matrix is too far from the Jacobian of the "
          "implicit Euler equations");
    precond->solve(r.data(), corr.data());
    accel.next(y, corr);
    sp->pattern->multiply(res.sys.blocks.data(), y.data(), Ay.data());
    phi_x(y, &px);
    for (int64_t k = 0; k < nd; ++k) r[k] = gw[k] - (Ay[k] - dt * px[k]);
    rnorm = norm_of(r);
  }
  // x' = x + P(x) + dt w: the direct term and the projection's (at the start positions); v
  // enters through dw = w - v (A' y) and the energies' start velocity.
  if (g.x)
    for (int64_t k = 0; k < nd; ++k) g.x[k] += gx_new[k];
  if (g.v) {
    sp->pattern->multiply(res.sys.blocks.data(), y.data(), Ay.data());
    for (int64_t k = 0; k < nd; ++k) g.v[k] += Ay[k];
  }
  run_adjoints(context(q, res.xe.data(), y, g, lagged ? g.geometry_x : g.x, g_mass.data()));
  projection_adjoint(context(p, x, y, g, lagged ? g.geometry_x : g.x, g_mass.data()), gx_new);
  add_density_gradient(t, g_mass, g);
}

}  // namespace

void implicit_step_backward(const ClothTopology& t, const StepParameters& p, const double* x,
                            const double* v, const double* v_new, const double* gx_new,
                            const double* gv_new, const StepFactor* factor, const StepGradients& g,
                            const ParallelFor& pfor, SolveCounts* counts) {
  if (p.newton_iterations > 1) {
    newton_backward(t, p, x, v, v_new, gx_new, gv_new, factor, g, pfor);
    return;
  }
  const int64_t n = t.num_vertices, nd = 3 * n;
  const double dt = p.dt;
  std::vector<double> gdv(nd), y(nd), dv(nd), w(nd);
  for (int64_t k = 0; k < nd; ++k) {
    gdv[k] = gv_new[k] + dt * gx_new[k];
    dv[k] = v_new[k] - v[k];
    // With the approximate backward, J is applied to nothing: the adjoints keep y^T dt f and
    // the J^T y of the velocity, and leave out every derivative of J w.
    w[k] = p.backward_no_jacobian_derivative ? 0.0 : v[k] + dv[k];
  }
  std::shared_ptr<CholeskyFactor> refactored;
  if (factor) {
    factor->solve(gdv.data(), y.data(), counts);
  } else if (contact_is_implicit(p)) {
    // The implicit function theorem at the forward's solution: the potential's Hessian there
    // (core/contact.h), the matrix whose factor the forward keeps.
    const auto sp = system_for(t, p);
    System sys;
    assemble(t, *sp, p, x, v, &sys, pfor);
    const ContactSet contacts(p, x, v, sys.mass.data());
    std::vector<double> hessian = sys.blocks;
    contacts.add_hessian(*sp, dv.data(), hessian.data());
    refactored = factor_blocks(t, p, *sp, hessian.data(), sys.mass.data(), x, v);
    refactored->solve(gdv.data(), y.data());
    if (counts) ++counts->factorizations;
  } else {
    const auto sp = system_for(t, p);
    System sys;
    assemble(t, *sp, p, x, v, &sys, pfor);
    refactored = factor_system(t, p, *sp, sys, x, v);
    refactored->solve(gdv.data(), y.data());
    if (counts) ++counts->factorizations;
  }

  // Direct dependence: x' = x + P(x) + dt (v + dv), v' = v + dv.
  if (g.x)
    for (int64_t k = 0; k < nd; ++k) g.x[k] += gx_new[k];
  if (g.v)
    for (int64_t k = 0; k < nd; ++k) g.v[k] += gdv[k];
  std::vector<double> mass;
  vertex_masses(t, p, &mass);
  std::vector<double> g_mass(n, 0.0);  // dL/d(vertex mass)

  const bool lagged = p.geometry_x != nullptr;
  const AdjointContext ctx{t,
                           p,
                           x,
                           v,
                           geometry_of(p, x),
                           lagged,
                           mass.data(),
                           y.data(),
                           dv.data(),
                           v_new,
                           w.data(),
                           g,
                           lagged ? g.geometry_x : g.x,
                           g_mass.data(),
                           pfor};
  run_adjoints(ctx);
  contact_adjoint(ctx);
  projection_adjoint(ctx, gx_new);

  add_density_gradient(t, g_mass, g);
}

}  // namespace diffcloth
