#include "core/collision/qp.h"

#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

namespace diffcloth::collision {

namespace {

// Lawson-Hanson NNLS in normal-equation form: min_{y>=0} |E y - f|^2 given H = E^T E, g = E^T f.
// Returns the number of outer iterations; `converged` is false when the limit was hit.
int nnls(const Eigen::MatrixXd& H, const Eigen::VectorXd& g, int max_outer, Eigen::VectorXd& y,
         std::vector<char>& passive, bool& converged) {
  const long m = g.size();
  const double tol_w = 1e-13;
  y.setZero(m);
  passive.assign(m, 0);
  std::vector<char> barred(m, 0);  // added once with a non-positive step: roundoff, keep out
  converged = false;
  int outer = 0;
  std::vector<long> idx;
  Eigen::VectorXd s;
  for (; outer < max_outer; ++outer) {
    Eigen::VectorXd w = g - H * y;
    long j = -1;
    double best = tol_w;
    for (long i = 0; i < m; ++i)
      if (!passive[i] && !barred[i] && w[i] > best) best = w[i], j = i;
    if (j < 0) {
      converged = true;
      break;
    }
    passive[j] = 1;
    for (int inner = 0; inner < 4 * m + 10; ++inner) {
      idx.clear();
      for (long i = 0; i < m; ++i)
        if (passive[i]) idx.push_back(i);
      const long p = static_cast<long>(idx.size());
      Eigen::MatrixXd Hp(p, p);
      Eigen::VectorXd gp(p);
      for (long a = 0; a < p; ++a) {
        gp[a] = g[idx[a]];
        for (long b = 0; b < p; ++b) Hp(a, b) = H(idx[a], idx[b]);
      }
      Eigen::VectorXd sp = Hp.ldlt().solve(gp);
      s.setZero(m);
      bool all_positive = true;
      for (long a = 0; a < p; ++a) {
        s[idx[a]] = sp[a];
        if (!(sp[a] > 0)) all_positive = false;
      }
      if (all_positive) {
        y = s;
        break;
      }
      if (inner == 0 && !(s[j] > 0)) {  // the column just added does not help: numerical tie
        passive[j] = 0;
        barred[j] = 1;
        break;
      }
      double alpha = 1;
      for (long i : idx)
        if (!(s[i] > 0)) alpha = std::min(alpha, y[i] / (y[i] - s[i]));
      y += alpha * (s - y);
      for (long i : idx)
        if (y[i] <= 1e-15 || !(s[i] > 0 || y[i] > 0)) passive[i] = 0, y[i] = 0;
    }
  }
  return outer;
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

  Eigen::MatrixXd H = Eigen::MatrixXd(Ahat * SparseRowMatrix(Ahat.transpose()));
  H.noalias() += bhat * bhat.transpose();

  Eigen::VectorXd y;
  std::vector<char> passive;
  bool converged = false;
  const int max_outer = options.max_iterations > 0 ? options.max_iterations : int(3 * k + 20);
  res.iterations = nnls(H, bhat, max_outer, y, passive, converged);
  res.converged = converged;

  const double rr = 1 - bhat.dot(y);  // = |E y - f|^2 at the NNLS optimum
  if (!(rr > 1e-12)) {
    res.feasible = false;
    res.converged = false;
    return res;
  }
  Eigen::VectorXd lam_hat = y / rr;
  Eigen::VectorXd u_hat = Ahat.transpose() * lam_hat;

  // Polish on the working set with a column-pivoted QR of A_P^T restricted to touched variables.
  std::vector<long> P;
  for (long r = 0; r < k; ++r)
    if (passive[r]) P.push_back(r);
  if (!P.empty()) {
    std::vector<long> col_of(n, -1), cols;
    for (long r : P)
      for (SparseRowMatrix::InnerIterator it(Ahat, r); it; ++it)
        if (col_of[it.col()] < 0) col_of[it.col()] = long(cols.size()), cols.push_back(it.col());
    const long p = long(P.size()), ne = long(cols.size());
    Eigen::MatrixXd AtP = Eigen::MatrixXd::Zero(ne, p);
    Eigen::VectorXd bP(p);
    for (long a = 0; a < p; ++a) {
      bP[a] = bhat[P[a]];
      for (SparseRowMatrix::InnerIterator it(Ahat, P[a]); it; ++it)
        AtP(col_of[it.col()], a) = it.value();
    }
    Eigen::ColPivHouseholderQR<Eigen::MatrixXd> qr(AtP);
    Eigen::VectorXd u_loc;
    if (qr.rank() == p) {
      // A_P^T Pi = Q R: v = R^-T Pi^T b, u = Q v, lambda = Pi R^-1 v.
      const auto R = qr.matrixQR().topLeftCorner(p, p).triangularView<Eigen::Upper>();
      Eigen::VectorXd v = R.transpose().solve(qr.colsPermutation().transpose() * bP);
      Eigen::VectorXd lp = qr.colsPermutation() * Eigen::VectorXd(R.solve(v));
      Eigen::VectorXd qv = Eigen::VectorXd::Zero(ne);
      qv.head(p) = v;
      u_loc = qr.householderQ() * qv;
      if (lp.minCoeff() >= 0) {
        lam_hat.setZero();
        for (long a = 0; a < p; ++a) lam_hat[P[a]] = lp[a];
      }
    } else {
      // Dependent working set: keep the NNLS multipliers, take the min-norm point of A_P u = b_P.
      u_loc = AtP.transpose().completeOrthogonalDecomposition().solve(bP);
    }
    u_hat.setZero(n);
    for (long e = 0; e < ne; ++e) u_hat[cols[e]] = u_loc[e];
  }

  res.z = x + s * u_hat.cwiseProduct(inv_sqrt_m);
  for (long r = 0; r < k; ++r) res.lambda[rows[r]] = s * lam_hat[r] / nu[rows[r]];

  const Eigen::VectorXd slack = G * res.z + h;
  for (long r = 0; r < k; ++r) {
    const double sl = slack[rows[r]] / (nu[rows[r]] * s);
    res.max_violation = std::max(res.max_violation, -sl);
    res.max_complementarity = std::max(res.max_complementarity, lam_hat[r] * std::abs(sl));
  }
  return res;
}

}  // namespace diffcloth::collision
