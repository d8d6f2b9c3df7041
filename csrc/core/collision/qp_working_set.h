// The Cholesky factor of the NNLS working set of the projection QP (qp_nnls.cpp), updated in
// place as constraints enter and leave.
#pragma once

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>

namespace diffcloth::collision::detail {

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
  // Replaces the factor by that of the whole matrix H (blocked dense Cholesky); false, with
  // the factor left empty, if H is not positive definite by the same test as append.
  bool factor(const Eigen::MatrixXd& H) {
    p_ = 0;
    const long p = H.rows();
    Eigen::LLT<Eigen::MatrixXd> llt(H);
    if (llt.info() != Eigen::Success) return false;
    const Eigen::MatrixXd L = llt.matrixL();
    for (long j = 0; j < p; ++j)
      if (!(L(j, j) * L(j, j) > 1e-13 * H(j, j))) return false;
    reserve(p);
    L_.topLeftCorner(p, p) = L;
    p_ = p;
    return true;
  }
  // Takes over a factor of p rows (the leading block of L); false if its size is wrong.
  bool adopt(Eigen::MatrixXd L, long p) {
    if (L.rows() < p || L.cols() < p) return false;
    L_.swap(L);
    p_ = p;
    return true;
  }
  // Hands the factor's storage over (the leading size() square block), leaving it empty.
  Eigen::MatrixXd release() {
    Eigen::MatrixXd out;
    out.swap(L_);
    p_ = 0;
    return out;
  }
  // The factor of H + sigma v v^T (v in factor order): a rank-one update (sigma > 0) or
  // downdate (sigma < 0); false, the factor then unusable, if a downdated pivot does not clear
  // the dependence test of append.
  bool rank_one(Eigen::VectorXd v, double sigma) {
    if (sigma == 0) return true;
    const double sign = sigma > 0 ? 1.0 : -1.0;
    v *= std::sqrt(std::abs(sigma));
    for (long k = 0; k < p_; ++k) {
      const double Lkk = L_(k, k), r2 = Lkk * Lkk + sign * v[k] * v[k];
      if (!(r2 > 1e-13 * (Lkk * Lkk + v[k] * v[k]))) return false;
      const double r = std::sqrt(r2), c = r / Lkk, sn = v[k] / Lkk;
      L_(k, k) = r;
      for (long i = k + 1; i < p_; ++i) {
        L_(i, k) = (L_(i, k) + sign * sn * v[i]) / c;
        v[i] = c * v[i] - sn * L_(i, k);
      }
    }
    return true;
  }
  // Keeps the first q members (the leading block of the factor is theirs).
  void truncate(long q) {
    for (long i = q; i < p_; ++i) L_.row(i).head(p_).setZero();
    p_ = std::min(p_, q);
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

}  // namespace diffcloth::collision::detail
