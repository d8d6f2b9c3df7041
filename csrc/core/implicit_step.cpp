// The implicit step's driver: the pattern of A, the assembly of (A, b) and the backward, each
// a loop over the energies of core/energies/ (energy.h), and the projection after the solve.
#include "core/implicit_step.h"

#include <Eigen/Dense>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <stdexcept>

#include "core/contact.h"
#include "core/energies/energy.h"
#include "core/energies/projection.h"
#include "core/step_diagnosis.h"

namespace diffcloth {

namespace {

// A (block storage), b and the vertex masses.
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

// The positions the geometry-dependent data is read at (wind normals, bending-table angle).
inline const double* geometry_of(const StepParameters& p, const double* x) {
  return p.geometry_x ? p.geometry_x : x;
}

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// Assembles A and b; `report` (if given) accumulates each energy's seconds and elements.
void assemble(const ClothTopology& t, const SystemPattern& sp, const StepParameters& p,
              const double* x, const double* v, System* sys, const ParallelFor& pfor,
              NewtonReport* report = nullptr) {
  vertex_masses(t, p, &sys->mass);
  sys->blocks.assign(9 * sp.pattern->num_blocks(), 0.0);
  sys->rhs.assign(3 * t.num_vertices, 0.0);
  const AssemblyContext ctx{
      t,   sp, p, x, v, geometry_of(p, x), sys->mass.data(), sys->blocks.data(), sys->rhs.data(),
      pfor};
  int count = 0;
  const Energy* const* energies = step_energies(&count);
  if (report && report->energy_seconds.empty())
    report->energy_seconds.assign(count, 0.0), report->energy_elements.assign(count, 0);
  for (int e = 0; e < count; ++e) {
    const int64_t elements = energies[e]->elements(t, p);
    if (elements == 0) continue;
    const auto t0 = Clock::now();
    energies[e]->assemble(ctx);
    if (report)
      report->energy_seconds[e] += seconds_since(t0), report->energy_elements[e] += elements;
  }
}

std::shared_ptr<const SystemPattern> system_for(const ClothTopology& t, const StepParameters& p) {
  std::vector<std::pair<int64_t, int64_t>> extra;
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const int64_t* vi = p.proximity_verts + 4 * c;
    for (int a = 0; a < 4; ++a)
      for (int b = a + 1; b < 4; ++b)
        if (vi[a] < p.num_vertices && vi[b] < p.num_vertices)  // cloth vertices only
          extra.emplace_back(std::min(vi[a], vi[b]), std::max(vi[a], vi[b]));
  }
  return t.system_with(extra);
}

// The numeric factor of the assembled A; if A is not positive definite, an error that says why
// (core/step_diagnosis.h). `report` (if given) accumulates the seconds.
std::shared_ptr<CholeskyFactor> factor_blocks(const ClothTopology& t, const StepParameters& p,
                                              const SystemPattern& sp, const double* blocks,
                                              const double* mass, const double* x, const double* v,
                                              NewtonReport* report = nullptr) {
  const auto t0 = Clock::now();
  struct Timer {
    NewtonReport* r;
    Clock::time_point t0;
    ~Timer() {
      if (r) r->factor_seconds += seconds_since(t0);
    }
  } timer{report, t0};
  std::vector<double> values(sp.pattern->entry_source().size());
  sp.pattern->to_csc(blocks, values.data());
  try {
    return sp.solver->factorize(values.data(), p.num_threads);
  } catch (const NotPositiveDefinite& e) {
    throw std::runtime_error(
        diagnose_indefinite_step(t, p, x, v, mass, e.column >= 0 ? e.column / 3 : -1));
  }
}

std::shared_ptr<CholeskyFactor> factor_system(const ClothTopology& t, const StepParameters& p,
                                              const SystemPattern& sp, const System& sys,
                                              const double* x, const double* v,
                                              NewtonReport* report = nullptr) {
  return factor_blocks(t, p, sp, sys.blocks.data(), sys.mass.data(), x, v, report);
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
  for (int64_t f = 0; f < t.num_faces; ++f)
    local_blocks(3, &t.faces[3 * f], &sp->face_block[9 * f]);
  sp->hinge_block.resize(16 * t.num_hinges);
  for (int64_t h = 0; h < t.num_hinges; ++h)
    local_blocks(4, &t.hinges[4 * h], &sp->hinge_block[16 * h]);
  sp->diag_block.resize(t.num_vertices);
  for (int64_t i = 0; i < t.num_vertices; ++i) sp->diag_block[i] = pat.block(i, i);
  sp->solver = std::make_shared<CholmodSolver>(static_cast<int>(3 * t.num_vertices), pat.col_ptr(),
                                               pat.row_index(), quick);
}

}  // namespace

std::vector<std::string> step_energy_names() {
  int count = 0;
  const Energy* const* energies = step_energies(&count);
  std::vector<std::string> names;
  for (int e = 0; e < count; ++e) names.emplace_back(energies[e]->name);
  return names;
}

// ---------------------------------------------------------------------------------------------
void ClothTopology::finalize() { build_system_pattern(*this, {}, false, &system); }

std::shared_ptr<const SystemPattern> ClothTopology::system_with(
    const std::vector<std::pair<int64_t, int64_t>>& extra_pairs) const {
  std::vector<std::pair<int64_t, int64_t>> missing;
  for (const auto& pr : extra_pairs)
    if (system.pattern->block(pr.first, pr.second) < 0) missing.push_back(pr);
  // A view of the mesh's own pattern (not owned: the topology outlives its steps).
  if (missing.empty())
    return std::shared_ptr<const SystemPattern>(&system, [](const SystemPattern*) {});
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

namespace {

double norm_of(const std::vector<double>& a) {
  double s = 0.0;
  for (double x : a) s += x * x;
  return std::sqrt(s);
}

// The residual system of the implicit Euler equations at end velocity w: the energies in
// residual mode (energy.h, position_lead) at x_e = x + dt w, with b - A (w - v) = -R(w).
struct Residual {
  std::vector<double> xe;  // x + dt w
  System sys;              // A' and b' at x_e
  std::vector<double> r;   // -R(w)
  // |R| / max(|M (w - v)|, dt |M g|): relative to the momentum change or, where the cloth
  // hardly moves, to the weight's impulse (|R| itself with neither)
  double relative = 0.0;
};

void residual_at(const ClothTopology& t, const SystemPattern& sp, const StepParameters& p,
                 const double* x, const double* v, const double* w, Residual* out,
                 const ParallelFor& pfor, NewtonReport* report = nullptr) {
  const int64_t nd = 3 * t.num_vertices;
  StepParameters q = p;
  q.residual_mode = true;
  out->xe.resize(nd);
  std::vector<double> dw(nd), Adw(nd), mdw(nd), mg(nd);
  for (int64_t k = 0; k < nd; ++k) out->xe[k] = x[k] + p.dt * w[k], dw[k] = w[k] - v[k];
  assemble(t, sp, q, out->xe.data(), v, &out->sys, pfor, report);
  sp.pattern->multiply(out->sys.blocks.data(), dw.data(), Adw.data());
  out->r.resize(nd);
  for (int64_t k = 0; k < nd; ++k) {
    out->r[k] = out->sys.rhs[k] - Adw[k];
    mdw[k] = out->sys.mass[k / 3] * dw[k];
    mg[k] = p.dt * out->sys.mass[k / 3] * p.gravity[k % 3];
  }
  const double scale = std::max(norm_of(mdw), norm_of(mg));
  out->relative = norm_of(out->r) / (scale > 0.0 ? scale : 1.0);
}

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

// Anderson acceleration (type II, a window of the last `window` iterates) of a fixed-point
// iteration w <- w + f(w), f a preconditioned residual: each call takes the current iterate
// and its f and returns the next iterate, the combination of the window's iterates whose
// residuals cancel best in the least-squares sense.
class Anderson {
 public:
  explicit Anderson(int window) : window_(window) {}
  void next(std::vector<double>& w, const std::vector<double>& f) {
    const Eigen::Map<const Eigen::VectorXd> wv(w.data(), w.size()), fv(f.data(), f.size());
    if (!w_prev_.size()) {
      w_prev_ = wv, f_prev_ = fv;
      for (size_t k = 0; k < w.size(); ++k) w[k] += f[k];
      return;
    }
    dw_.push_back(wv - w_prev_), df_.push_back(fv - f_prev_);
    if (static_cast<int>(dw_.size()) > window_) dw_.erase(dw_.begin()), df_.erase(df_.begin());
    w_prev_ = wv, f_prev_ = fv;
    const int k = static_cast<int>(df_.size());
    Eigen::MatrixXd F(fv.size(), k), W(fv.size(), k);
    for (int j = 0; j < k; ++j) F.col(j) = df_[j], W.col(j) = dw_[j];
    const Eigen::VectorXd gamma = F.colPivHouseholderQr().solve(fv);
    const Eigen::VectorXd out = wv + fv - (W + F) * gamma;
    for (size_t q = 0; q < w.size(); ++q) w[q] = out[q];
  }

 private:
  int window_;
  Eigen::VectorXd w_prev_, f_prev_;
  std::vector<Eigen::VectorXd> dw_, df_;
};

constexpr int kAndersonWindow = 20;
constexpr int kMaxBackwardIterations = 500;

}  // namespace

void implicit_step_forward(const ClothTopology& t, const StepParameters& p, const double* x,
                           const double* v, double* x_new, double* v_new,
                           std::shared_ptr<CholeskyFactor>* factor_out, const ParallelFor& pfor,
                           NewtonReport* report) {
  NewtonReport rep;
  auto solve = [&rep](const CholeskyFactor& f, const double* b, double* out) {
    const auto t0 = Clock::now();
    f.solve(b, out);
    rep.solve_seconds += seconds_since(t0);
  };
  const auto sp = system_for(t, p);
  System sys;
  assemble(t, *sp, p, x, v, &sys, pfor, &rep);
  const int64_t nd = 3 * t.num_vertices;
  std::vector<double> dv(nd, 0.0), delta(nd, 0.0);
  std::shared_ptr<CholeskyFactor> L;
  if (contact_is_implicit(p)) {
    // The proximity pairs at the end of the step (core/contact.h): Newton's method on the
    // step's potential, from dv = 0.
    const ContactSet contacts(p, x, v, sys.mass.data());
    auto factorize = [&](const double* blocks) {
      return factor_blocks(t, p, *sp, blocks, sys.mass.data(), x, v, &rep);
    };
    ContactReport cr;
    const auto t0 = Clock::now();
    const double factor_before = rep.factor_seconds, solve_before = rep.solve_seconds;
    rep.iterations =
        contact_solve(p, *sp, contacts, sys.blocks, sys.rhs, v, &dv, &L, &cr, &rep, factorize);
    rep.residual = cr.relative;
    rep.contact_seconds = seconds_since(t0) - (rep.factor_seconds - factor_before) -
                          (rep.solve_seconds - solve_before);
    rep.contact_pairs = contacts.size();
    rep.contact_friction_pairs = contacts.friction_pairs();
    // The factor kept for the backward is the Hessian's at the solution (the implicit function
    // theorem's matrix), as the backward would factor it anew: either gives the same bits.
    if (factor_out) {
      // at dv as the backward sees it, (v + dv) - v
      std::vector<double> dv_seen(nd), hessian = sys.blocks;
      for (int64_t k = 0; k < nd; ++k) dv_seen[k] = (v[k] + dv[k]) - v[k];
      contacts.add_hessian(*sp, dv_seen.data(), hessian.data());
      L = factorize(hessian.data());
    }
  } else {
    L = factor_system(t, p, *sp, sys, x, v, &rep);
    solve(*L, sys.rhs.data(), dv.data());
  }
  for (int64_t k = 0; k < nd; ++k) v_new[k] = v[k] + dv[k];
  if (p.newton_iterations > 1) {
    // Newton-like iterations from the linearized step: the preconditioned residual
    // P^-1 (-R(w)), P the linearized step's matrix at the first end positions, accelerated
    // (Anderson): the model's matrix leaves out the stiffness tables' slope and the
    // compressive terms, so the plain iteration converges only linearly.
    // A step that stops unconverged returns the iterate of the smallest residual (the
    // accelerated iteration need not decrease it monotonically, and with contact's kinks it
    // can wander): never worse than the linearized step it started from.
    Residual res;
    std::vector<double> step(nd), best(v_new, v_new + nd);
    double best_residual = std::numeric_limits<double>::infinity();
    Anderson accel(kAndersonWindow);
    for (;;) {
      residual_at(t, *sp, p, x, v, v_new, &res, pfor, &rep);
      if (!std::isfinite(res.relative) && !std::isfinite(best_residual))
        throw std::runtime_error("the Newton iterations of the step diverged (residual " +
                                 std::to_string(res.relative) + " after " +
                                 std::to_string(rep.iterations) + " iterations)");
      if (res.relative < best_residual) {
        best_residual = res.relative;
        std::copy(v_new, v_new + nd, best.begin());
      }
      if (res.relative <= p.newton_tol || rep.iterations >= p.newton_iterations ||
          !std::isfinite(res.relative)) {
        if (res.relative > best_residual) std::copy(best.begin(), best.end(), v_new);
        rep.residual = best_residual;
        break;
      }
      if (rep.iterations == 1) {
        System ns;  // the iteration matrix at the first end positions
        assemble(t, *sp, p, res.xe.data(), v_new, &ns, pfor, &rep);
        L = factor_system(t, p, *sp, ns, res.xe.data(), v_new, &rep);
      }
      solve(*L, res.r.data(), step.data());
      std::vector<double> w(v_new, v_new + nd);
      accel.next(w, step);
      std::copy(w.begin(), w.end(), v_new);
      ++rep.iterations;
    }
  }
  projection(p, t.num_vertices, x, sys.mass.data(), delta.data());
  for (int64_t k = 0; k < nd; ++k) x_new[k] = x[k] + delta[k] + p.dt * v_new[k];
  if (report) *report = rep;
  // The Newton step's backward factors its own preconditioner at the converged end positions
  // (the same on every call: a second backward gives the same bits).
  if (factor_out) *factor_out = p.newton_iterations > 1 ? nullptr : std::move(L);
}

namespace {

// The backward of the Newton step: the implicit function theorem at the root w of R. With
// -R(w) = phi(x_e, v, w - v) (the residual system, x_e = x + dt w), J_R = A' - dt dphi/dx_e, and
// dL/d(input) = y^T dphi/d(input) for J_R^T y = dL/dw.
void newton_backward(const ClothTopology& t, const StepParameters& p, const double* x,
                     const double* v, const double* w, const double* gx_new, const double* gv_new,
                     const CholeskyFactor* factor, const StepGradients& g,
                     const ParallelFor& pfor) {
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
                            const double* gv_new, const CholeskyFactor* factor,
                            const StepGradients& g, const ParallelFor& pfor) {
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
  if (contact_is_implicit(p) && !factor) {
    // The implicit function theorem at the forward's solution: the potential's Hessian there
    // (core/contact.h), the matrix whose factor the forward keeps.
    const auto sp = system_for(t, p);
    System sys;
    assemble(t, *sp, p, x, v, &sys, pfor);
    const ContactSet contacts(p, x, v, sys.mass.data());
    std::vector<double> hessian = sys.blocks;
    contacts.add_hessian(*sp, dv.data(), hessian.data());
    refactored = factor_blocks(t, p, *sp, hessian.data(), sys.mass.data(), x, v);
    factor = refactored.get();
    factor->solve(gdv.data(), y.data());
  } else {
    if (!factor) {
      const auto sp = system_for(t, p);
      System sys;
      assemble(t, *sp, p, x, v, &sys, pfor);
      refactored = factor_system(t, p, *sp, sys, x, v);
      factor = refactored.get();
    }
    factor->solve(gdv.data(), y.data());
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
    std::shared_ptr<CholeskyFactor> L = factor_system(t, p, *sp, sys, x, v);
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
