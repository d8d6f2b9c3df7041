// The implicit step's forward (implicit_step.h): the linearized step, with the implicit contact
// (core/contact.h) or one solve, the Newton iterations that follow it, and the projection after
// the solve; the timing of its parts.
#include "core/implicit_step.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <stdexcept>

#include "core/anderson.h"
#include "core/contact.h"
#include "core/energies/projection.h"
#include "core/implicit_step_internal.h"

namespace diffcloth {

using detail::Anderson;
using detail::assemble;
using detail::Clock;
using detail::factor_blocks;
using detail::factor_system;
using detail::kAndersonWindow;
using detail::Residual;
using detail::residual_at;
using detail::seconds_since;
using detail::System;
using detail::system_for;

void implicit_step_forward(const ClothTopology& t, const StepParameters& p, const double* x,
                           const double* v, double* x_new, double* v_new,
                           std::shared_ptr<StepFactor>* factor_out, const ParallelFor& pfor,
                           NewtonReport* report, int64_t scene) {
  NewtonReport rep;
  auto solve = [&rep](const CholeskyFactor& f, const double* b, double* out) {
    const auto t0 = Clock::now();
    f.solve(b, out);
    rep.solve_seconds += seconds_since(t0);
  };
  bool built = false;
  const auto sp = system_for(t, p, &built);
  rep.solver.pattern_builds += built;
  System sys;
  assemble(t, *sp, p, x, v, &sys, pfor, &rep);
  const int64_t nd = 3 * t.num_vertices;
  std::vector<double> dv(nd, 0.0), delta(nd, 0.0);
  std::shared_ptr<CholeskyFactor> L;
  std::shared_ptr<StepFactor> kept;  // for the backward
  // Factor reuse (core/factor_reuse.h): the scene's recent factor, if of this pattern.
  const bool reuse = p.linear_solver_reuse && p.newton_iterations == 1;
  if (reuse) L = t.recent_factors->take(scene, sp->id);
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
    rep.solver.cg_iterations += cr.cg_iterations;
    rep.contact_seconds = seconds_since(t0) - (rep.factor_seconds - factor_before) -
                          (rep.solve_seconds - solve_before);
    rep.contact_pairs = contacts.size();
    rep.contact_friction_pairs = contacts.friction_pairs();
    if (reuse) t.recent_factors->keep(scene, {L, sp->id, false});
    // The factor kept for the backward is the Hessian's at the solution (the implicit function
    // theorem's matrix), as the backward would factor it anew: either gives the same bits.
    // With factor reuse, the Hessian itself with the last factor as preconditioner.
    if (factor_out) {
      // at dv as the backward sees it, (v + dv) - v
      std::vector<double> dv_seen(nd), hessian = sys.blocks;
      for (int64_t k = 0; k < nd; ++k) dv_seen[k] = (v[k] + dv[k]) - v[k];
      contacts.add_hessian(*sp, dv_seen.data(), hessian.data());
      kept = reuse && L
                 ? std::make_shared<StepFactor>(L, sp->solver, sp->pattern, std::move(hessian))
                 : std::make_shared<StepFactor>(factorize(hessian.data()));
    }
  } else if (reuse) {
    int it = -1;
    const bool tried = L != nullptr;
    if (tried) {
      const auto t0 = Clock::now();
      it = reuse_cg(*sp->pattern, sys.blocks.data(), *L, sys.rhs.data(), dv.data(), kReuseTolerance,
                    kReuseMaxIterations);
      rep.solve_seconds += seconds_since(t0);
      ++rep.solver.pcg_solves, rep.solver.cg_iterations += it < 0 ? kReuseMaxIterations : it;
      if (it < 0) ++rep.solver.fallbacks;
    }
    if (it < 0) {
      L = factor_system(t, p, *sp, sys, x, v, &rep);
      solve(*L, sys.rhs.data(), dv.data());
    }
    // A solve that took long, or did not converge (the matrix changes too fast for reuse),
    // makes the next step refactor directly.
    const bool slow = it > kReuseRefactorAfter || (tried && it < 0);
    t.recent_factors->keep(scene, {L, sp->id, slow});
    if (factor_out)
      kept = it < 0 ? std::make_shared<StepFactor>(L)
                    : std::make_shared<StepFactor>(L, sp->solver, sp->pattern, sys.blocks);
  } else {
    L = factor_system(t, p, *sp, sys, x, v, &rep);
    solve(*L, sys.rhs.data(), dv.data());
    if (factor_out) kept = std::make_shared<StepFactor>(L);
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
  if (factor_out) *factor_out = p.newton_iterations > 1 ? nullptr : std::move(kept);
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
