#include "core/collision/qp.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

namespace diffcloth::collision {

namespace {

using SparseColMatrix = Eigen::SparseMatrix<double, Eigen::ColMajor, long>;

// Cholesky factor of H[order, order] for the NNLS working set, updated as constraints enter
// (a triangular solve, O(p^2)) and leave (a rank-one update of the trailing block), instead of
// refactoring the working set at every step (O(p^3)).
class WorkingSetCholesky {
 public:
  long size() const { return p_; }
  // Appends a column with H[order, j] = h, H[j, j] = hjj; false if it is dependent on the set.
  bool append(const Eigen::VectorXd& h, double hjj) {
    reserve(p_ + 1);
    Eigen::VectorXd l = h;
    if (p_ > 0) L_.topLeftCorner(p_, p_).triangularView<Eigen::Lower>().solveInPlace(l);
    const double d2 = hjj - l.squaredNorm();
    if (!(d2 > 1e-13 * hjj)) return false;
    L_.row(p_).head(p_) = l.transpose();
    L_(p_, p_) = std::sqrt(d2);
    ++p_;
    return true;
  }
  void remove(long q) {
    const long t = p_ - q - 1;
    Eigen::VectorXd v = L_.block(q + 1, q, t, 1);
    for (long i = q + 1; i < p_; ++i) {
      L_.row(i - 1).head(q) = L_.row(i).head(q);
      for (long j = q + 1; j <= i; ++j) L_(i - 1, j - 1) = L_(i, j);
    }
    for (long a = 0; a < t; ++a) {  // trailing block: T' T'^T = T T^T + v v^T
      const double Lkk = L_(q + a, q + a), r = std::hypot(Lkk, v[a]);
      const double c = r / Lkk, sn = v[a] / Lkk;
      L_(q + a, q + a) = r;
      for (long i = a + 1; i < t; ++i) {
        L_(q + i, q + a) = (L_(q + i, q + a) + sn * v[i]) / c;
        v[i] = c * v[i] - sn * L_(q + i, q + a);
      }
    }
    L_.row(p_ - 1).head(p_).setZero();
    --p_;
  }
  Eigen::VectorXd solve(Eigen::VectorXd rhs) const {
    const auto T = L_.topLeftCorner(p_, p_).triangularView<Eigen::Lower>();
    T.solveInPlace(rhs);
    T.transpose().solveInPlace(rhs);
    return rhs;
  }

 private:
  void reserve(long cap) {
    if (L_.rows() >= cap) return;
    const long c = std::max(cap, 2 * long(L_.rows()) + 8);
    Eigen::MatrixXd N = Eigen::MatrixXd::Zero(c, c);
    N.topLeftCorner(p_, p_) = L_.topLeftCorner(p_, p_);
    L_.swap(N);
  }
  Eigen::MatrixXd L_;
  long p_ = 0;
};

// Lawson-Hanson NNLS in normal-equation form: min_{y>=0} |E y - f|^2 given
// H = E^T E = S + g g^T (S sparse, symmetric) and g = E^T f.
// Returns the number of outer iterations; `converged` is false when the limit was hit.
int nnls(const SparseColMatrix& S, const Eigen::VectorXd& g, int max_outer, Eigen::VectorXd& y,
         std::vector<char>& passive, bool& converged) {
  const long m = g.size();
  const double tol_w = 1e-13;
  y.setZero(m);
  passive.assign(m, 0);
  std::vector<char> barred(m, 0);  // dependent, or added with a non-positive step: keep out
  std::vector<long> order, pos(m, -1);  // working set in factor order; position of each
  WorkingSetCholesky chol;
  converged = false;
  int outer = 0;
  Eigen::VectorXd diag = S.diagonal();
  auto remove_at = [&](long q) {
    const long i = order[q];
    chol.remove(q);
    order.erase(order.begin() + q);
    passive[i] = 0;
    pos[i] = -1;
    y[i] = 0;
    for (long a = q; a < long(order.size()); ++a) pos[order[a]] = a;
  };
  for (; outer < max_outer; ++outer) {
    const Eigen::VectorXd w = g - (S * y + g * g.dot(y));
    long j = -1;
    double best = tol_w;
    for (long i = 0; i < m; ++i)
      if (!passive[i] && !barred[i] && w[i] > best) best = w[i], j = i;
    if (j < 0) {
      converged = true;
      break;
    }
    const long p0 = long(order.size());
    Eigen::VectorXd h(p0);
    for (long a = 0; a < p0; ++a) h[a] = g[order[a]] * g[j];
    for (SparseColMatrix::InnerIterator it(S, j); it; ++it)
      if (pos[it.row()] >= 0) h[pos[it.row()]] += it.value();
    if (!chol.append(h, diag[j] + g[j] * g[j])) {
      barred[j] = 1;
      continue;
    }
    passive[j] = 1;
    pos[j] = p0;
    order.push_back(j);
    for (int inner = 0; inner < 4 * m + 10; ++inner) {
      const long p = long(order.size());
      Eigen::VectorXd gp(p);
      for (long a = 0; a < p; ++a) gp[a] = g[order[a]];
      const Eigen::VectorXd sp = chol.solve(gp);
      bool all_positive = true;
      for (long a = 0; a < p; ++a)
        if (!(sp[a] > 0)) all_positive = false;
      if (all_positive) {
        for (long a = 0; a < p; ++a) y[order[a]] = sp[a];
        break;
      }
      if (inner == 0 && pos[j] >= 0 && !(sp[pos[j]] > 0)) {  // numerical tie: keep j out
        remove_at(pos[j]);
        barred[j] = 1;
        break;
      }
      double alpha = 1;
      for (long a = 0; a < p; ++a) {
        const long i = order[a];
        if (!(sp[a] > 0)) alpha = std::min(alpha, y[i] / (y[i] - sp[a]));
      }
      for (long a = 0; a < p; ++a) y[order[a]] += alpha * (sp[a] - y[order[a]]);
      for (long a = p - 1; a >= 0; --a) {
        const long i = order[a];
        if (y[i] <= 1e-15 || !(sp[a] > 0 || y[i] > 0)) remove_at(a);
      }
      if (order.empty()) break;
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

  const SparseColMatrix S = SparseColMatrix(Ahat * SparseRowMatrix(Ahat.transpose()));

  Eigen::VectorXd y;
  std::vector<char> passive;
  bool converged = false;
  const int max_outer = options.max_iterations > 0 ? options.max_iterations : int(3 * k + 20);
  res.iterations = nnls(S, bhat, max_outer, y, passive, converged);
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
