// The implicit contact of the step (contact.h): the end-of-step potential of the proximity
// pairs, its Newton solve and its backward.
#include "core/contact.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include "core/energies/proximity_term.h"

namespace diffcloth {

namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// IPC's C1 friction smoothing: f1(s) = 2 s / e - s^2 / e^2 for s < e, 1 beyond; f0 = int f1.
template <class T>
inline T friction_f1(const T& s, double eps) {
  if (value(s) >= eps) return T(1.0);
  return s * (2.0 / eps) - s * s * (1.0 / (eps * eps));
}
inline double friction_f0(double s, double eps) {
  if (s >= eps) return s - eps / 3.0;
  return s * s / eps - s * s * s / (3.0 * eps * eps);
}

// f1(s) / s, and its derivative's f1'(s), finite at s = 0.
inline double friction_f1_over_s(double s, double eps) {
  return s >= eps ? 1.0 / s : 2.0 / eps - s / (eps * eps);
}
inline double friction_f1_slope(double s, double eps) {
  return s >= eps ? 0.0 : 2.0 / eps - 2.0 * s / (eps * eps);
}

double dot_of(const std::vector<double>& a, const std::vector<double>& b) {
  double s = 0.0;
  for (size_t k = 0; k < a.size(); ++k) s += a[k] * b[k];
  return s;
}
double norm_of(const std::vector<double>& a) { return std::sqrt(dot_of(a, a)); }

// Conjugate gradients on the block matrix `blocks` (pattern sp) preconditioned with `factor`,
// from x = 0, to |r| <= tol |b|. Returns the iterations, or -1 when it did not get there
// within max_iterations.
int preconditioned_cg(const SystemPattern& sp, const std::vector<double>& blocks,
                      const CholeskyFactor& factor, const double* b, double* x, double tol,
                      int max_iterations) {
  const size_t nd = static_cast<size_t>(3 * sp.pattern->num_vertices());
  std::vector<double> r(b, b + nd), z(nd), q(nd), Aq(nd);
  std::fill(x, x + nd, 0.0);
  const double target = tol * norm_of(r);
  if (!(norm_of(r) > 0)) return 0;
  factor.solve(r.data(), z.data());
  q = z;
  double rz = dot_of(r, z);
  for (int it = 1; it <= max_iterations; ++it) {
    sp.pattern->multiply(blocks.data(), q.data(), Aq.data());
    const double qAq = dot_of(q, Aq);
    if (!(qAq > 0)) return -1;
    const double alpha = rz / qAq;
    for (size_t k = 0; k < nd; ++k) x[k] += alpha * q[k], r[k] -= alpha * Aq[k];
    if (norm_of(r) <= target) return it;
    factor.solve(r.data(), z.data());
    const double rz_new = dot_of(r, z);
    const double beta = rz_new / rz;
    rz = rz_new;
    for (size_t k = 0; k < nd; ++k) q[k] = z[k] + beta * q[k];
  }
  return -1;
}

}  // namespace

ContactSet::ContactSet(const StepParameters& p, const double* x, const double* v,
                       const double* mass)
    : p_(p) {
  const double dt = p.dt, r = p.repulsion_thickness;
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const ProximityTerm term = proximity_term(p, x, c);
    if (!term.geo.ok || !(term.k > 0)) continue;
    ContactPair cp;
    cp.c = c;
    cp.n = term.geo.n;
    cp.k = term.k;
    cp.d_start = 0.0;
    double inv_m = 0.0;
    for (int a = 0; a < 4; ++a) {
      const int64_t i = term.verts[a];
      cp.w[a] = term.geo.w[a];
      const V xe = node_x(p, x, i) + node_v(p, v, i) * dt;
      cp.d_start += cp.w[a] * dot(cp.n, xe);
      cp.u_start = cp.u_start + node_v(p, v, i) * cp.w[a];
      inv_m += cp.w[a] * cp.w[a] * inv_mass(p, mass, i);
    }
    const double mu = pair_friction(p, term.verts);
    const double viol = r - term.geo.d;
    if (mu > 0 && viol > 0 && inv_m > 0) {
      cp.mu_fn = mu * penalty_force(viol, term.k, r, p.repulsion_linear_depth);
      const double slope = p.friction_cap / (dt * inv_m);
      cp.eps = 2.0 * cp.mu_fn / slope;
      // a friction whose smoothing speed is below kMinFrictionSpeed (a coefficient or normal
      // force at the edge of underflow: eps^2 would be 0) is no friction
      if (!(cp.eps > kMinFrictionSpeed)) cp.mu_fn = 0.0;
    }
    pairs_.push_back(cp);
  }
}

double ContactSet::end_distance(const ContactPair& cp, const double* dv) const {
  const int64_t* vi = p_.proximity_verts + 4 * cp.c;
  double d = cp.d_start;
  for (int a = 0; a < 4; ++a)
    if (is_free(p_, vi[a])) d += p_.dt * cp.w[a] * dot(cp.n, load3(dv, vi[a]));
  return d;
}

V ContactSet::tangential(const ContactPair& cp, const double* dv) const {
  const int64_t* vi = p_.proximity_verts + 4 * cp.c;
  V u = cp.u_start;
  for (int a = 0; a < 4; ++a)
    if (is_free(p_, vi[a])) u = u + load3(dv, vi[a]) * cp.w[a];
  return u - cp.n * dot(cp.n, u);
}

double ContactSet::energy(const double* dv) const {
  const double r = p_.repulsion_thickness, dt = p_.dt;
  double e = 0.0;
  for (const ContactPair& cp : pairs_) {
    const double viol = r - end_distance(cp, dv);
    e += penalty_energy(viol, cp.k, r, p_.repulsion_linear_depth);
    if (cp.mu_fn > 0) {
      const V u = tangential(cp, dv);
      e += dt * cp.mu_fn * friction_f0(std::sqrt(dot(u, u)), cp.eps);
    }
  }
  return e;
}

void ContactSet::add_gradient(const double* dv, double* g) const {
  const double r = p_.repulsion_thickness, dt = p_.dt;
  for (const ContactPair& cp : pairs_) {
    const int64_t* vi = p_.proximity_verts + 4 * cp.c;
    const double viol = r - end_distance(cp, dv);
    V f;  // the gradient's vector per unit weight
    if (viol > 0) f = cp.n * (-dt * penalty_force(viol, cp.k, r, p_.repulsion_linear_depth));
    if (cp.mu_fn > 0) {
      const V u = tangential(cp, dv);
      const double s = std::sqrt(dot(u, u));
      f = f + u * (dt * cp.mu_fn * friction_f1_over_s(s, cp.eps));
    }
    for (int a = 0; a < 4; ++a)
      if (is_free(p_, vi[a])) add3(g, vi[a], f * cp.w[a]);
  }
}

void ContactSet::add_hessian(const SystemPattern& sp, const double* dv, double* blocks) const {
  const double r = p_.repulsion_thickness, dt = p_.dt;
  for (const ContactPair& cp : pairs_) {
    const int64_t* vi = p_.proximity_verts + 4 * cp.c;
    double M[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    const double* nv = &cp.n.x;
    const double viol = r - end_distance(cp, dv);
    if (viol > 0) {
      const double s = dt * dt * penalty_stiffness(viol, cp.k, r, p_.repulsion_linear_depth);
      for (int q = 0; q < 3; ++q)
        for (int c = 0; c < 3; ++c) M[3 * q + c] += s * nv[q] * nv[c];
    }
    if (cp.mu_fn > 0) {
      const V u = tangential(cp, dv);
      const double s = std::sqrt(dot(u, u));
      const double a = dt * cp.mu_fn * friction_f1_over_s(s, cp.eps);
      const double b = dt * cp.mu_fn * friction_f1_slope(s, cp.eps);
      const V uh = s > 0 ? u * (1.0 / s) : V();
      const double* uv = &uh.x;
      // a (T - uh uh^T) + b uh uh^T, T = I - n n^T
      for (int q = 0; q < 3; ++q)
        for (int c = 0; c < 3; ++c)
          M[3 * q + c] +=
              a * ((q == c ? 1.0 : 0.0) - nv[q] * nv[c] - uv[q] * uv[c]) + b * uv[q] * uv[c];
    }
    for (int a = 0; a < 4; ++a)
      for (int c = 0; c < 4; ++c)
        if (vi[a] <= vi[c] && is_free(p_, vi[a]) && is_free(p_, vi[c]))
          add_block(sp, blocks, vi[a], vi[c], M, cp.w[a] * cp.w[c]);
  }
}

void ContactSet::count(const double* dv, int64_t* active, int64_t* sliding) const {
  *active = *sliding = 0;
  for (const ContactPair& cp : pairs_) {
    if (p_.repulsion_thickness - end_distance(cp, dv) > 0) ++*active;
    if (cp.mu_fn > 0) {
      const V u = tangential(cp, dv);
      if (std::sqrt(dot(u, u)) >= cp.eps) ++*sliding;
    }
  }
}

int contact_solve(const StepParameters& p, const SystemPattern& sp, const ContactSet& contacts,
                  const std::vector<double>& blocks, const std::vector<double>& rhs,
                  const double* v, std::vector<double>* dv_out,
                  std::shared_ptr<CholeskyFactor>* factor, ContactReport* out, NewtonReport* report,
                  const std::function<std::shared_ptr<CholeskyFactor>(const double*)>& factorize) {
  std::vector<double>& dv = *dv_out;
  const size_t nd = rhs.size();
  // From v' = 0: the end positions at the start ones, where the first Newton step is the
  // step linearized at the start (ArcSim's).
  for (size_t k = 0; k < nd; ++k) dv[k] = -v[k];
  std::vector<double> Adv(nd), G(nd), H, step(nd), minus_g(nd);
  std::vector<double> trial(nd), A_step(nd), A_trial(nd), G_trial(nd);
  auto gradient_at = [&](const std::vector<double>& at, const std::vector<double>& A_at,
                         std::vector<double>* g) {
    for (size_t k = 0; k < nd; ++k) (*g)[k] = A_at[k] - rhs[k];
    contacts.add_gradient(at.data(), g->data());
  };
  sp.pattern->multiply(blocks.data(), dv.data(), Adv.data());
  gradient_at(dv, Adv, &G);
  const double scale = std::max(norm_of(rhs), 1e-300);
  int iterations = 0, last_cg = 0;
  double moved = std::numeric_limits<double>::infinity();  // the last iteration's largest move
  double g_prev1 = moved, g_prev2 = moved;
  for (;;) {
    const double gnorm = norm_of(G);
    out->relative = gnorm / std::max(scale, norm_of(Adv));
    // Converged when the gradient is at rounding level, or a full Newton step moved no vertex
    // by more than kContactMove (Newton's quadratic convergence: the error after it is far
    // smaller still), or the gradient, small, no longer falls (rounding); at most
    // kContactMaxNewton iterations.
    const bool stalled = iterations >= 3 && out->relative < kContactStall && gnorm > 0.1 * g_prev2;
    if (iterations > 0 && (out->relative <= kContactTolerance || moved <= kContactMove || stalled ||
                           iterations >= kContactMaxNewton))
      break;
    g_prev2 = g_prev1, g_prev1 = gnorm;
    // The Newton direction, H step = -G: the conjugate gradients preconditioned with the last
    // factor while they converge quickly, else a factorization of this H.
    H = blocks;
    contacts.add_hessian(sp, dv.data(), H.data());
    for (size_t k = 0; k < nd; ++k) minus_g[k] = -G[k];
    bool solved = false;
    if (*factor && last_cg <= kContactRefactorAfter) {
      // an inexact Newton direction: the forcing term sqrt(relative), at most 0.1
      const double forcing = std::max(std::min(0.1, std::sqrt(out->relative)), 1e-12);
      const auto t0 = Clock::now();
      last_cg =
          preconditioned_cg(sp, H, **factor, minus_g.data(), step.data(), forcing, kContactMaxCG);
      if (report) report->solve_seconds += seconds_since(t0);
      solved = last_cg >= 0;
      if (solved)
        out->cg_iterations += last_cg;
      else
        last_cg = kContactMaxCG + 1;
    }
    if (!solved) {
      *factor = factorize(H.data());
      ++out->factorizations;
      last_cg = 0;
      const auto t0 = Clock::now();
      (*factor)->solve(minus_g.data(), step.data());
      if (report) report->solve_seconds += seconds_since(t0);
    }
    ++iterations;
    // The step length: the minimizer of Phi along the direction (convex there), found on its
    // slope G(dv + alpha step) . step by the Illinois method in [0, 1] (1 where Phi still
    // falls).
    sp.pattern->multiply(blocks.data(), step.data(), A_step.data());
    auto slope_at = [&](double alpha) {
      for (size_t k = 0; k < nd; ++k) {
        trial[k] = dv[k] + alpha * step[k];
        A_trial[k] = Adv[k] + alpha * A_step[k];
      }
      gradient_at(trial, A_trial, &G_trial);
      return dot_of(G_trial, step);
    };
    const double s0 = dot_of(G, step);
    const double s1 = slope_at(1.0);
    double trial_alpha = 1.0;
    if (s0 < 0 && s1 > 0) {
      double lo = 0.0, hi = 1.0, slo = s0, shi = s1;
      int side = 0;
      for (int ls = 0; ls < 60 && hi - lo > 1e-3 * hi; ++ls) {
        double alpha = (lo * shi - hi * slo) / (shi - slo);
        if (!(alpha > lo && alpha < hi)) alpha = 0.5 * (lo + hi);
        const double sa = slope_at(alpha);
        if (sa > 0) {
          hi = alpha, shi = sa;
          if (side == 1) slo *= 0.5;
          side = 1;
        } else {
          lo = alpha, slo = sa;
          if (side == -1) shi *= 0.5;
          side = -1;
        }
      }
      trial_alpha = lo > 0 ? lo : hi;  // the side where Phi still falls, unless none was found
      slope_at(trial_alpha);
    }
    moved = 0.0;  // dt |dv_new - dv| of a full step; a shortened one does not count
    if (trial_alpha == 1.0)
      for (size_t k = 0; k < nd; ++k) moved = std::max(moved, p.dt * std::fabs(step[k]));
    else
      moved = std::numeric_limits<double>::infinity();
    dv.swap(trial);
    Adv.swap(A_trial);
    G.swap(G_trial);
  }
  out->iterations = iterations;
  contacts.count(dv.data(), &out->active, &out->sliding);
  return iterations;
}

void contact_adjoint(const AdjointContext& ctx) {
  const StepParameters& p = ctx.p;
  const StepGradients& g = ctx.g;
  if (!contact_is_implicit(p)) return;
  const bool want_mu = g.friction || g.obstacle_friction;
  if (!(g.x || g.v || g.density || g.obstacle_x || g.obstacle_v || want_mu)) return;
  const double dt = p.dt, r = p.repulsion_thickness;
  // Duals: 0..11 the positions of the pair's nodes, 12..23 their velocities, 24 the sum of
  // w^2 / m over its cloth nodes (through the masses), 25 the friction coefficient.
  using D = Dual<26>;
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const ProximityTerm term = proximity_term(p, ctx.x, c);
    if (!term.geo.ok || !(term.k > 0)) continue;
    const int64_t* vi = term.verts;
    V3<D> X[4], Vs[4];
    load_nodes_dual<26>(p, ctx.x, false, vi, 0, X);
    load_nodes_dual<26>(p, ctx.v, true, vi, 12, Vs);
    const ProximityGeometry<D> geo = proximity_geometry(term.kind, X, p.proximity_absolute);
    const D k = term.k0 * geo.m;
    // the end distance and relative velocity at the forward's dv (held fixed)
    D d(0.0);
    V3<D> u, Y;
    double inv_m_v = 0.0;
    D inv_m(0.0);
    for (int a = 0; a < 4; ++a) {
      V3<D> ve = Vs[a];
      if (is_free(p, vi[a])) {
        ve = ve + V3<D>::load(ctx.dv + 3 * vi[a]);
        Y = Y + V3<D>::load(ctx.y + 3 * vi[a]) * geo.w[a];
        inv_m_v += term.geo.w[a] * term.geo.w[a] / ctx.mass[vi[a]];
        inv_m += geo.w[a] * geo.w[a] * (1.0 / ctx.mass[vi[a]]);
      }
      d += geo.w[a] * dot(geo.n, X[a] + ve * dt);
      u = u + ve * geo.w[a];
    }
    const D viol = r - d;
    // -grad Phi_c . y: the repulsion's dt k viol^2 / (2 r) n . Y minus the friction's
    // dt phi(u_t) . Y
    D s(0.0);
    const double h = p.repulsion_linear_depth;
    if (viol.v > 0) s = penalty_force(viol, k, r, h) * dt * dot(geo.n, Y);
    const bool obstacle = has_obstacle(p, vi);
    const double mu_v = obstacle ? p.obstacle_friction : p.friction;
    double* g_mu = obstacle ? g.obstacle_friction : g.friction;
    const D viol0 = r - geo.d;
    if ((mu_v > 0 || g_mu) && viol0.v > 0 && inv_m_v > 0) {
      D mu = D::variable(mu_v, 25);
      inv_m.d[24] = 1.0;
      const D fn = penalty_force(viol0, k, r, h);
      const D mu_fn = mu * fn;
      const D slope = p.friction_cap / (dt * inv_m);
      const D eps = 2.0 * mu_fn / slope;
      const V3<D> ut = u - geo.n * dot(geo.n, u);
      const D sl = safe_sqrt(dot(ut, ut));
      // phi(u) = mu f_n f1(s) / s u, with f1(s) / s = 2 / e - s / e^2 below e (at mu = 0,
      // or e below kMinFrictionSpeed where the forward has no friction: the sliding force,
      // whose derivative in mu the gradient takes)
      const bool smoothed = eps.v > kMinFrictionSpeed && sl.v < eps.v;
      if (smoothed || sl.v > 0) {
        const D ratio = smoothed ? 2.0 / eps - sl / (eps * eps) : 1.0 / sl;
        s -= dt * mu_fn * ratio * dot(ut, Y);
      }
    }
    add_node_grads<26>(p, g.x, g.obstacle_x, vi, 0, s);
    add_node_grads<26>(p, g.v, g.obstacle_v, vi, 12, s);
    if (g_mu) *g_mu += s.d[25];
    if (s.d[24] != 0.0)  // through sum w^2 / m: d/dm_a = -w_a^2 / m_a^2
      for (int a = 0; a < 4; ++a)
        if (is_free(p, vi[a])) {
          const double wa = term.geo.w[a], m = ctx.mass[vi[a]];
          ctx.g_mass[vi[a]] += s.d[24] * (-wa * wa / (m * m));
        }
  }
}

}  // namespace diffcloth
