// The projection QP (qp.h): the normalized problem, its warm starts, one solve of it (NNLS, then
// the polish on the working set) and the result in the caller's variables.
#include "core/collision/qp.h"

#include <algorithm>
#include <cmath>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/collision/qp_internal.h"

namespace diffcloth::collision {

namespace {

using detail::nnls;
using detail::NNLSStart;
using detail::NNLSWork;
using detail::working_set_solve;

// Margins of QPResult::strict, relative to the problem's scale (multipliers to the largest,
// slacks to the largest violation at x).
constexpr double kStrictMargin = 1e-9;

// One solve of the normalized least-distance problem min |u| s.t. Ahat u >= bhat (NNLS from
// `warm`, then the polish on its working set), in the numbering of Ahat's rows.
struct Attempt {
  Eigen::VectorXd u, lambda;  // the point and multipliers, normalized
  Eigen::VectorXd slack;      // Ahat u - bhat
  std::vector<char> passive;  // the final working set
  bool feasible = true, converged = false, strict = false;
  int iterations = 0;
  long changes = 0, started = 0, reused = 0;
  double max_violation = 0, max_complementarity = 0;
  std::vector<long> factor_order;  // the last working set, in factor order, and its factor
  Eigen::MatrixXd factor_L;        // (when asked for)
};

Attempt solve_from(const SparseRowMatrix& Ahat, const Eigen::VectorXd& bhat,
                   const std::vector<long>& warm, NNLSStart start, bool keep_factor, int max_outer,
                   double min_residual) {
  const long k = Ahat.rows(), n = Ahat.cols();
  Attempt at;
  Eigen::VectorXd y;
  NNLSWork work;
  if (keep_factor) start.final_order = &at.factor_order, start.final_L = &at.factor_L;
  at.iterations =
      nnls(Ahat, bhat, warm, start, max_outer, min_residual, y, at.passive, at.converged, work);
  if (!at.converged && !warm.empty() && 1 - bhat.dot(y) > min_residual) {  // the warm start
    NNLSStart cold;                                                        // is only a hint:
    cold.final_order = start.final_order, cold.final_L = start.final_L;    // retry
    at.iterations +=
        nnls(Ahat, bhat, {}, cold, max_outer, min_residual, y, at.passive, at.converged, work);
  }
  at.changes = work.changes;
  at.started = work.started;
  at.reused = work.reused;
  const double rr = 1 - bhat.dot(y);  // = |E y - f|^2 at the NNLS optimum
  if (!(rr > min_residual)) {
    at.feasible = false;
    return at;
  }
  Eigen::VectorXd lam_hat = y / rr;
  Eigen::VectorXd u_hat = Ahat.transpose() * lam_hat;

  // Polish on the working set: the exact multipliers and min-norm point of A_P u = b_P.
  std::vector<long> P;
  for (long r = 0; r < k; ++r)
    if (at.passive[r]) P.push_back(r);
  Eigen::VectorXd lp, up;
  bool polished = false;
  if (!P.empty() && working_set_solve(Ahat, bhat, P, lp, up)) {
    u_hat = up;
    polished = lp.minCoeff() > kStrictMargin * lp.maxCoeff();
    if (lp.minCoeff() >= 0) {
      lam_hat.setZero();
      for (size_t a = 0; a < P.size(); ++a) lam_hat[P[a]] = lp[long(a)];
    }
  } else if (!P.empty()) {
    // Dependent working set: keep the NNLS multipliers, take the min-norm point of A_P u = b_P.
    std::vector<long> col_of(n, -1), cols;
    for (long r : P)
      for (SparseRowMatrix::InnerIterator it(Ahat, r); it; ++it)
        if (col_of[it.col()] < 0) col_of[it.col()] = long(cols.size()), cols.push_back(it.col());
    const long p = long(P.size()), ne = long(cols.size());
    Eigen::MatrixXd AP = Eigen::MatrixXd::Zero(p, ne);
    Eigen::VectorXd bP(p);
    for (long a = 0; a < p; ++a) {
      bP[a] = bhat[P[a]];
      for (SparseRowMatrix::InnerIterator it(Ahat, P[a]); it; ++it)
        AP(a, col_of[it.col()]) = it.value();
    }
    const Eigen::VectorXd u_loc = AP.completeOrthogonalDecomposition().solve(bP);
    u_hat.setZero(n);
    for (long e = 0; e < ne; ++e) u_hat[cols[e]] = u_loc[e];
  }
  at.slack = Ahat * u_hat - bhat;
  at.strict = at.converged && polished;
  for (long r = 0; r < k; ++r) {
    at.max_violation = std::max(at.max_violation, -at.slack[r]);
    at.max_complementarity = std::max(at.max_complementarity, lam_hat[r] * std::abs(at.slack[r]));
    if (!at.passive[r] && !(at.slack[r] > kStrictMargin)) at.strict = false;
  }
  at.u = std::move(u_hat);
  at.lambda = std::move(lam_hat);
  return at;
}

}  // namespace

QPResult solve_projection_qp(const Eigen::VectorXd& x, const Eigen::VectorXd& mass,
                             const SparseRowMatrix& G, const Eigen::VectorXd& h,
                             const QPOptions& options) {
  const long n = x.size(), m = G.rows();
  if (mass.size() != n)
    throw std::invalid_argument("mass: expected " + std::to_string(n) + " entries, got " +
                                std::to_string(mass.size()));
  if (G.cols() != n)
    throw std::invalid_argument("G: expected " + std::to_string(n) + " columns, got " +
                                std::to_string(G.cols()));
  if (h.size() != m)
    throw std::invalid_argument("h: expected " + std::to_string(m) + " entries, got " +
                                std::to_string(h.size()));
  for (long i = 0; i < n; ++i)
    if (!(mass[i] > 0) || !std::isfinite(mass[i]))
      throw std::invalid_argument("mass: expected positive finite entries, got " +
                                  std::to_string(mass[i]) + " at " + std::to_string(i));

  QPResult res;
  res.z = x;
  res.lambda.setZero(m);
  res.converged = true;
  res.strict = true;  // until the solve says otherwise: z = x does not depend on a start
  if (m == 0) return res;

  const Eigen::VectorXd inv_sqrt_m = mass.cwiseSqrt().cwiseInverse();
  const Eigen::VectorXd c = G * x + h;  // slack at the unconstrained minimum
  // Rows of A = G W^-1/2, normalized; constraint i reads a_i u >= b_i with b = -c.
  std::vector<long> rows;
  std::vector<double> nu(m, 0.0);
  double s = 0;
  for (long i = 0; i < m; ++i) {
    double sq = 0;
    for (SparseRowMatrix::InnerIterator it(G, i); it; ++it) {
      const double a = it.value() * inv_sqrt_m[it.col()];
      sq += a * a;
    }
    nu[i] = std::sqrt(sq);
    if (nu[i] == 0) {
      if (c[i] < -1e-12 * (1 + std::abs(h[i]))) res.feasible = false;
      continue;
    }
    rows.push_back(i);
    s = std::max(s, -c[i] / nu[i]);
  }
  if (!res.feasible) {
    res.converged = false;
    return res;
  }
  if (s <= 0) return res;  // x already satisfies every constraint
  res.strict = false;

  const long k = static_cast<long>(rows.size());
  SparseRowMatrix Ahat(k, n);
  {
    std::vector<Eigen::Triplet<double, long>> trip;
    for (long r = 0; r < k; ++r)
      for (SparseRowMatrix::InnerIterator it(G, rows[r]); it; ++it)
        trip.emplace_back(r, it.col(), it.value() * inv_sqrt_m[it.col()] / nu[rows[r]]);
    Ahat.setFromTriplets(trip.begin(), trip.end());
  }
  Eigen::VectorXd bhat(k);
  for (long r = 0; r < k; ++r) bhat[r] = -c[rows[r]] / (nu[rows[r]] * s);

  std::vector<long> warm;  // options.warm_start in the numbering of `rows`
  if (!options.warm_start.empty()) {
    std::vector<long> row_of(m, -1);
    for (long r = 0; r < k; ++r) row_of[rows[r]] = r;
    for (long i : options.warm_start)
      if (i >= 0 && i < m && row_of[i] >= 0) warm.push_back(row_of[i]);
  }
  const int max_outer = options.max_iterations > 0 ? options.max_iterations : int(3 * k + 20);
  // |u| / s = sqrt((1 - rr) / rr) at the optimum, rr = |E y - f|^2 = 1 - bhat^T y.
  if (!(options.max_move_ratio > 0))
    throw std::invalid_argument("max_move_ratio: expected > 0, got " +
                                std::to_string(options.max_move_ratio));
  const double ratio2 = options.max_move_ratio * options.max_move_ratio;
  const double min_residual = 1 / (1 + ratio2);
  NNLSStart start;
  start.prefix = options.warm_prefix;
  std::vector<long> factor_rows;  // options.warm_factor's rows in the numbering of `rows`
  Eigen::MatrixXd factor_L;
  if (const WorkingSetFactor* wf = options.warm_factor; wf && !wf->rows.empty()) {
    std::vector<long> row_of(m, -1);
    for (long r = 0; r < k; ++r) row_of[rows[r]] = r;
    bool usable = wf->scale > 0 && wf->L && long(wf->L->rows()) >= long(wf->rows.size()) &&
                  long(wf->L->cols()) >= long(wf->rows.size());
    for (long i : wf->rows) {
      usable = usable && i >= 0 && i < m && row_of[i] >= 0;
      if (usable) factor_rows.push_back(row_of[i]);
    }
    if (usable) {
      const long p = long(factor_rows.size());
      factor_L = wf->L->topLeftCorner(p, p);
      start.factor_rows = &factor_rows;
      start.factor_L = &factor_L;
      const double ratio = s / wf->scale;  // H = H_factor + (1 - ratio^2) g g^T
      start.factor_sigma = 1 - ratio * ratio;
    }
  }
  Attempt best = solve_from(Ahat, bhat, warm, start, options.keep_factor, max_outer, min_residual);
  res.iterations = best.iterations;
  res.changes = best.changes;
  res.started = best.started;
  res.reused = best.reused;
  if (options.keep_factor && !best.factor_order.empty()) {
    res.factor = std::make_shared<WorkingSetFactor>();
    for (long r : best.factor_order) res.factor->rows.push_back(rows[r]);
    res.factor->L = std::make_shared<const Eigen::MatrixXd>(std::move(best.factor_L));
    res.factor->scale = s;
  }
  res.converged = best.converged;
  res.feasible = best.feasible;
  res.strict = best.strict;
  if (!best.feasible) {
    res.converged = false;
    return res;
  }
  res.z = x + s * best.u.cwiseProduct(inv_sqrt_m);
  for (long r = 0; r < k; ++r) res.lambda[rows[r]] = s * best.lambda[r] / nu[rows[r]];
  res.max_violation = best.max_violation;
  res.max_complementarity = best.max_complementarity;
  return res;
}

}  // namespace diffcloth::collision
