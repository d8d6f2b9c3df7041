// The proximity constraints at the end of the step (ModelOptions(contact="implicit"),
// ModelFlag CONTACT_IMPLICIT): implicit Euler for the contact forces, the other forces
// linearized at the start as in the rest of the step.
//
// With A and b the step's system without the proximity terms, the end velocity v' = v + dv
// minimizes the step's potential
//
//     Phi(dv) = 1/2 dv^T A dv - b^T dv + sum_c E_c(d_c(dv)) + dt sum_c D_c(u_c(dv)),
//
// convex in dv. Per proximity pair c (core/proximity.h; its normal n, weights w, stiffness k
// and start distance d0 from the start positions):
//   * the repulsion E(r - d) at the end distance
//     d = sum_a w_a n . (x_a + dt v'_a) (an obstacle node at x_o + dt v_o), the penalty of the
//     end positions, so that a pair that enters the penalty within the step brings the force
//     of where it ends, not the stiffness of where it started. E is ArcSim's penalty
//     k u^3 / (6 r) up to the depth h = repulsion_linear_depth and its C2 continuation with the
//     stiffness of that depth, k h / r, beyond (a force growing linearly): the resting cloth sits
//     at ArcSim's depth (micrometres, below h), and the Newton iterations from a deep start
//     need no halvings of the depth on the way out, which the cubic's force ~ u^2 would take;
//   * Coulomb friction on the end's tangential relative velocity u = T sum_a w_a v'_a
//     (T = I - n n^T), D = mu f_n f0(|u|), f_n = k (r - d0)^2 / (2 r) the normal force at the
//     start (0 for a pair that starts outside the penalty), f0' = f1 with
//     f1(s) = 2 s / e - s^2 / e^2 below e and 1 above (IPC's C1 smoothing): |f| = mu f_n while
//     sliding faster than e = 2 mu f_n / c, and a stiff viscous force of slope c below it,
//     c = K / (dt sum_a w_a^2 / m_a) (K = friction_cap), so that a load below mu f_n holds the
//     cloth with a creep of load / c.
// Newton's method with an exact line search on Phi solves it, from v' = 0, each Newton system
// by the conjugate gradients preconditioned with the last factor (refactored when they do not
// converge within a bound). The backward is the implicit function theorem's: it solves with
// the Hessian of Phi at the solution (the Jacobian of its gradient, symmetric; the forward
// keeps its factor when a backward will follow) and differentiates the pairs' forces at the
// end positions and velocities.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <vector>

#include "core/energies/energy.h"

namespace diffcloth {

// The implicit contact's penalty of depth u (contact.h): its energy, force (dE/du) and
// stiffness (d^2E/du^2) for stiffness k, thickness r and linear depth h (0: the cubic
// throughout).
template <class T>
inline T penalty_energy(const T& u, const T& k, double r, double h) {
  if (!(value(u) > 0)) return T(0.0);
  if (!(h > 0)) return k * u * u * u * (1.0 / (6 * r));
  if (value(u) <= h) return k * u * u * u * (1.0 / (6 * r));
  const T e = u - h;
  return k * ((h * h * h / 6 + h * h / 2 * e) / r) + k * e * e * (h / (2 * r));
}
template <class T>
inline T penalty_force(const T& u, const T& k, double r, double h) {
  if (!(value(u) > 0)) return T(0.0);
  if (!(h > 0)) return k * u * u * (1.0 / (2 * r));
  if (value(u) <= h) return k * u * u * (1.0 / (2 * r));
  return k * (h * h / (2 * r)) + k * (u - h) * (h / r);
}
template <class T>
inline T penalty_stiffness(const T& u, const T& k, double r, double h) {
  if (!(value(u) > 0)) return T(0.0);
  if (!(h > 0)) return k * u * (1.0 / r);
  if (value(u) <= h) return k * u * (1.0 / r);
  return k * (h / r);
}

// Is the implicit contact on for this step? (With Newton iterations of the whole step,
// newton_iterations > 1, every force is already taken at the end of the step.)
inline bool contact_is_implicit(const StepParameters& p) {
  return p.contact_implicit && p.newton_iterations == 1 && p.num_proximity > 0;
}

// One proximity pair as the end-of-step potential sees it (values from the start positions).
struct ContactPair {
  int64_t c;         // index of the pair in the step's proximity inputs
  V n;               // normal
  double w[4];       // weights
  double k;          // stiffness (times the mollifier)
  double d_start;    // the end distance at dv = 0: sum_a w_a n . (x_a + dt v_a)
  V u_start;         // the relative velocity at dv = 0: sum_a w_a v_a (obstacles: v_o)
  double mu_fn = 0;  // mu times the start normal force (0: no friction)
  double eps = 0;    // the friction's smoothing velocity, 2 mu f_n / c
};

class ContactSet {
 public:
  // The pairs of the step at the start positions x, velocities v and vertex masses.
  ContactSet(const StepParameters& p, const double* x, const double* v, const double* mass);
  bool empty() const { return pairs_.empty(); }
  int64_t size() const { return static_cast<int64_t>(pairs_.size()); }
  // the pairs with friction (a normal force at the start and a coefficient above 0)
  int64_t friction_pairs() const {
    int64_t k = 0;
    for (const ContactPair& cp : pairs_) k += cp.mu_fn > 0;
    return k;
  }
  // sum_c E_c + dt sum_c D_c at dv (3n).
  double energy(const double* dv) const;
  // Adds the gradient of energy() to g (3n).
  void add_gradient(const double* dv, double* g) const;
  // Adds the Hessian of energy() to the blocks of A (the pattern with the proximity pairs).
  void add_hessian(const SystemPattern& sp, const double* dv, double* blocks) const;
  // Pairs in the repulsion's penalty at dv, and those sliding faster than their e.
  void count(const double* dv, int64_t* active, int64_t* sliding) const;

 private:
  double end_distance(const ContactPair& cp, const double* dv) const;
  V tangential(const ContactPair& cp, const double* dv) const;
  const StepParameters& p_;
  std::vector<ContactPair> pairs_;
};

// The Newton iterations' limits: the relative gradient |grad Phi| / max(|b|, |A dv|) at which
// they stop, the largest move of a vertex (m) by a full Newton step at which they stop, the
// relative gradient below which they also stop when it no longer falls tenfold in two
// iterations (rounding), the most iterations, the conjugate gradients' most iterations per
// Newton direction, and the conjugate gradients' count past which the next direction
// refactors instead.
constexpr double kContactTolerance = 1e-12;
constexpr double kContactMove = 1e-13;
constexpr double kContactStall = 1e-9;
constexpr int kContactMaxNewton = 60;
constexpr int kContactMaxCG = 30;
constexpr int kContactRefactorAfter = 12;
// The smallest smoothing speed e (m/s) of a pair's friction: below it (a friction coefficient
// or normal force at the edge of underflow, e^2 = 0) the pair has none.
constexpr double kMinFrictionSpeed = 1e-100;

// What a contact solve did.
struct ContactReport {
  int iterations = 0;      // Newton iterations
  double relative = 0.0;   // the final |grad Phi| / max(|b|, |A dv|)
  int factorizations = 0;  // of the Newton systems
  int64_t cg_iterations = 0;
  int64_t active = 0;   // pairs in the repulsion's penalty at the solution
  int64_t sliding = 0;  // pairs sliding faster than their smoothing velocity
};

// Solves the step's potential for dv (3n) from the system without the proximity terms (blocks
// and rhs of A and b on pattern sp) and the start velocities v, by Newton's method from
// v' = 0 with an exact line search. `factor` receives the last factor (of the Hessian at the
// solution or at an iterate before it); `report` accumulates the solves' seconds and
// `factorize` those of the factorizations. Returns the Newton iterations.
int contact_solve(const StepParameters& p, const SystemPattern& sp, const ContactSet& contacts,
                  const std::vector<double>& blocks, const std::vector<double>& rhs,
                  const double* v, std::vector<double>* dv, std::shared_ptr<CholeskyFactor>* factor,
                  ContactReport* out, NewtonReport* report,
                  const std::function<std::shared_ptr<CholeskyFactor>(const double*)>& factorize);

// The backward's part of the contact terms: adds y^T d(-grad Phi_contact)/d(input) at the
// forward's dv (held fixed) to the gradients of ctx (x, v, obstacle_x, obstacle_v, the masses,
// friction and obstacle_friction).
void contact_adjoint(const AdjointContext& ctx);

}  // namespace diffcloth
