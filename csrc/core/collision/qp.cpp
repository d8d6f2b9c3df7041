#include "core/collision/qp.h"

#include <SuiteSparseQR.hpp>
#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/collision/cholmod_workspace.h"

namespace diffcloth::collision {

namespace {

// Margins of QPResult::strict, relative to the problem's scale (multipliers to the largest,
// slacks to the largest violation at x).
constexpr double kStrictMargin = 1e-9;
// A dependent constraint is a member's near copy when the other members' coefficients in its
// combination sum to at most this fraction of that member's.
constexpr double kSwapOthers = 0.25;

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

// Lawson-Hanson NNLS in normal-equation form: min_{y>=0} |E y - f|^2 given
// H = E^T E = A A^T + g g^T (A sparse, one unit-norm row per constraint) and g = E^T f.
// Columns of A A^T are formed when a constraint enters the working set, never all of it.
// `warm`: indices to start the working set from (dependent ones and those that would get a
// non-positive coefficient are left out). Returns the number of outer iterations; `converged`
// is false when the limit was hit, or when the residual |E y - f|^2 = 1 - g^T y, which only
// falls, drops below `min_residual` (then the caller's problem counts as infeasible).
// `work` counts what it did (NNLSWork).
struct NNLSWork {
  long changes = 0;  // constraints that entered or left the working set one at a time (the
                     // warm set, factored as a block, is not counted)
  long started = 0;  // warm-set members kept in the first working set
  long reused = 0;   // of those, taken from an earlier factor
};
// Where nnls starts beyond its warm set (QPOptions::warm_prefix and warm_factor, in the
// numbering of A's rows); `factor_L` is taken over. `final_order` / `final_L` (if given)
// receive the last working set and its factor (QPOptions::keep_factor).
struct NNLSStart {
  long prefix = 0;
  const std::vector<long>* factor_rows = nullptr;
  Eigen::MatrixXd* factor_L = nullptr;
  double factor_sigma = 0;  // the factor is of H - sigma g g^T (restricted to its rows)
  std::vector<long>* final_order = nullptr;
  Eigen::MatrixXd* final_L = nullptr;
};
int nnls(const SparseRowMatrix& A, const Eigen::VectorXd& g, const std::vector<long>& warm,
         const NNLSStart& start, int max_outer, double min_residual, Eigen::VectorXd& y,
         std::vector<char>& passive, bool& converged, NNLSWork& work) {
  const long m = g.size();
  const double tol_w = 1e-13;
  y.setZero(m);
  passive.assign(m, 0);
  std::vector<char> barred(m, 0);       // dependent, or added with a non-positive step: keep out
  std::vector<char> swapped(m, 0);      // entered once in place of a member it depended on
  std::vector<long> order, pos(m, -1);  // working set in factor order; position of each
  WorkingSetCholesky chol;
  converged = false;
  int outer = 0;
  const SparseColMatrix AC(A);  // column access: which constraints touch a variable
  auto remove_at = [&](long q) {
    ++work.changes;
    const long i = order[q];
    chol.remove(q);
    order.erase(order.begin() + q);
    passive[i] = 0;
    pos[i] = -1;
    y[i] = 0;
    for (long a = q; a < long(order.size()); ++a) pos[order[a]] = a;
  };
  auto column = [&](long j) {  // H[order, j]
    const long p0 = long(order.size());
    Eigen::VectorXd h(p0);
    for (long a = 0; a < p0; ++a) h[a] = g[order[a]] * g[j];
    for (SparseRowMatrix::InnerIterator aj(A, j); aj; ++aj)
      for (SparseColMatrix::InnerIterator it(AC, aj.col()); it; ++it)
        if (pos[it.row()] >= 0) h[pos[it.row()]] += aj.value() * it.value();
    return h;
  };
  auto diag = [&](long j) { return A.row(j).squaredNorm() + g[j] * g[j]; };
  auto working_rhs = [&]() {
    Eigen::VectorXd gp(order.size());
    for (size_t a = 0; a < order.size(); ++a) gp[long(a)] = g[order[a]];
    return gp;
  };
  if (!warm.empty()) {
    // Start from the warm set: append its independent members, then drop those with a
    // non-positive coefficient until the least-squares solution on the set is positive, which
    // is a valid Lawson-Hanson iterate. The members the earlier factor holds come first, from
    // it (corrected for the scale); the others all at once by a blocked Cholesky when there
    // is no earlier factor and the set is independent, else one at a time.
    std::vector<char> in_warm(m, 0), in_prefix(m, 0);
    for (size_t a = 0; a < warm.size(); ++a) {
      const long j = warm[a];
      if (j < 0 || j >= m) continue;
      in_warm[j] = 1;
      if (long(a) < start.prefix) in_prefix[j] = 1;
    }
    if (start.factor_rows && !start.factor_rows->empty()) {
      const std::vector<long>& fr = *start.factor_rows;
      std::vector<char> seen(m, 0);
      bool valid = true;
      for (long j : fr) {
        valid = valid && j >= 0 && j < m && !seen[j];
        if (valid) seen[j] = 1;
      }
      if (valid && chol.adopt(std::move(*start.factor_L), long(fr.size()))) {
        Eigen::VectorXd gp(fr.size());
        for (size_t a = 0; a < fr.size(); ++a) gp[long(a)] = g[fr[a]];
        if (chol.rank_one(gp, start.factor_sigma)) {
          order = fr;
          for (size_t a = 0; a < order.size(); ++a) pos[order[a]] = long(a), passive[order[a]] = 1;
          for (long a = long(order.size()) - 1; a >= 0; --a)
            if (!in_warm[order[a]]) remove_at(a), --work.changes;
          work.reused = long(order.size());
        } else {
          chol.truncate(0);
        }
      }
    }
    if (order.empty()) {
      for (long j : warm) {
        if (j < 0 || j >= m || pos[j] >= 0) continue;
        pos[j] = long(order.size());
        order.push_back(j);
      }
      const long p0 = long(order.size());
      Eigen::MatrixXd H(p0, p0);
      for (long a = 0; a < p0; ++a) H.col(a) = column(order[a]);
      if (chol.factor(H)) {
        for (long j : order) passive[j] = 1;
      } else {
        const std::vector<long> todo = order;
        for (long j : todo) pos[j] = -1;
        order.clear();
        for (long j : todo) {
          ++work.changes;
          if (!chol.append(column(j), diag(j))) continue;
          passive[j] = 1;
          pos[j] = long(order.size());
          order.push_back(j);
        }
      }
    } else {
      for (long j : warm) {
        if (j < 0 || j >= m || pos[j] >= 0) continue;
        ++work.changes;
        if (!chol.append(column(j), diag(j))) continue;
        passive[j] = 1;
        pos[j] = long(order.size());
        order.push_back(j);
      }
    }
    // The leading members that are a start by themselves (start.prefix).
    long lead = 0;
    while (lead < long(order.size()) && in_prefix[order[lead]]) ++lead;
    bool fell_back = false;
    while (!order.empty()) {
      const Eigen::VectorXd sp = chol.solve(working_rhs());
      bool all_positive = true;
      for (long a = 0; a < long(order.size()); ++a)
        if (!(sp[a] > 0)) all_positive = false;
      if (all_positive) {
        for (size_t a = 0; a < order.size(); ++a) y[order[a]] = sp[long(a)];
        break;
      }
      if (!fell_back && lead > 0 && lead < long(order.size())) {
        fell_back = true;
        for (long a = long(order.size()) - 1; a >= lead; --a) {
          passive[order[a]] = 0;
          pos[order[a]] = -1;
        }
        order.resize(lead);
        chol.truncate(lead);
        continue;
      }
      for (long a = long(order.size()) - 1; a >= 0; --a)
        if (!(sp[a] > 0)) remove_at(a);
    }
    work.started = long(order.size());
  }
  Eigen::VectorXd u(A.cols());
  for (; outer < max_outer; ++outer) {
    if (!(1 - g.dot(y) > min_residual)) break;  // (nearly) infeasible: no use going on
    // w = g - H y, with S y = A (A^T y): two products with A, cheaper than one with S.
    u.noalias() = A.transpose() * y;
    const Eigen::VectorXd w = g - (A * u + g * g.dot(y));
    long j = -1;
    double best = tol_w;
    for (long i = 0; i < m; ++i)
      if (!passive[i] && !barred[i] && w[i] > best) best = w[i], j = i;
    if (j < 0) {
      converged = true;
      break;
    }
    ++work.changes;
    const Eigen::VectorXd hj = column(j);
    double carried = 0;  // the coefficient j takes over from a member it replaces
    if (!chol.append(hj, diag(j))) {
      // j (nearly) depends on the working set, yet would lower the residual. Where it is a
      // near copy of one member (a nearly parallel constraint, and tighter: the coefficients
      // of its combination are that member's but for kSwapOthers), swap it for that member,
      // which hands j its coefficient, once per constraint, so that the tighter one ends
      // active whichever entered first; else keep j out.
      long q = -1;
      if (!swapped[j] && !order.empty()) {
        const Eigen::VectorXd alpha = chol.solve(hj).cwiseAbs();
        const double top = alpha.maxCoeff(&q);
        if (!(alpha.sum() - top <= kSwapOthers * top)) q = -1;  // not one member's near copy
      }
      if (q < 0) {
        barred[j] = 1;
        continue;
      }
      swapped[j] = 1;
      carried = y[order[q]];
      remove_at(q);
      ++work.changes;
      if (!chol.append(column(j), diag(j))) {
        barred[j] = 1;
        continue;
      }
    }
    const long p0 = long(order.size());
    passive[j] = 1;
    pos[j] = p0;
    order.push_back(j);
    y[j] = carried;
    for (int inner = 0; inner < 4 * m + 10; ++inner) {
      const long p = long(order.size());
      const Eigen::VectorXd sp = chol.solve(working_rhs());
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
  if (start.final_order) *start.final_order = order;
  if (start.final_L) *start.final_L = chol.release();
  return outer;
}

// The equality-constrained problem on a working set P (rows of A): min |u| s.t. A_P u = b_P,
// i.e. lambda_P = (A_P A_P^T)^-1 b_P and u = A_P^T lambda_P. Uses the R factor of a sparse QR
// of A_P^T (A_P^T E = Q R, Q discarded) and two corrections from the residual (corrected
// semi-normal equations, as accurate as applying Q). Returns false when SPQR fails or finds
// A_P rank deficient; then `dependent` (if given) holds the positions in P that SPQR moved
// behind the rank.
bool working_set_solve(const SparseRowMatrix& A, const Eigen::VectorXd& b,
                       const std::vector<long>& P, Eigen::VectorXd& lp, Eigen::VectorXd& u,
                       std::vector<long>* dependent = nullptr) {
  const long p = long(P.size()), n = A.cols();
  long nnz = 0;
  for (long r : P) nnz += A.row(r).nonZeros();
  cholmod::LongCommon& cc = cholmod_workspace();
  const cholmod::LongSparse B = cholmod::allocate_sparse(cc, n, p, nnz);
  if (!B) return false;
  auto* Bp = static_cast<SuiteSparse_long*>(B->p);
  auto* Bi = static_cast<SuiteSparse_long*>(B->i);
  auto* Bx = static_cast<double*>(B->x);
  long q = 0;
  for (long a = 0; a < p; ++a) {
    Bp[a] = q;
    for (SparseRowMatrix::InnerIterator it(A, P[a]); it; ++it)
      Bi[q] = it.col(), Bx[q++] = it.value();
  }
  Bp[p] = q;
  cholmod::LongSparse R = cc.own<cholmod_sparse>();
  cholmod::LongPermutation E_owner = cc.own_array<SuiteSparse_long>(p);
  const SuiteSparse_long rank =
      SuiteSparseQR<double>(SPQR_ORDERING_DEFAULT, SPQR_DEFAULT_TOL, p, B.get(), cholmod::out(R),
                            cholmod::out(E_owner), cc.get());
  const SuiteSparse_long* const E = E_owner.get();
  bool ok = rank == p && R != nullptr;
  if (rank >= 0 && rank < p && R != nullptr && dependent) {
    dependent->clear();
    for (long j = long(rank); j < p; ++j) dependent->push_back(E ? long(E[j]) : j);
  }
  if (ok) {
    using Map = Eigen::Map<const Eigen::SparseMatrix<double, Eigen::ColMajor, long>>;
    const Map Rm(long(R->nrow), long(R->ncol), long(static_cast<SuiteSparse_long*>(R->p)[R->ncol]),
                 static_cast<const long*>(R->p), static_cast<const long*>(R->i),
                 static_cast<const double*>(R->x));
    const Eigen::SparseMatrix<double, Eigen::ColMajor, long> Rs(Rm.topLeftCorner(p, p));
    auto solve_normal = [&](const Eigen::VectorXd& rhs) {  // (A_P A_P^T)^-1 rhs
      Eigen::VectorXd t(p);
      for (long j = 0; j < p; ++j) t[j] = rhs[E ? long(E[j]) : j];
      Rs.transpose().triangularView<Eigen::Lower>().solveInPlace(t);
      Rs.triangularView<Eigen::Upper>().solveInPlace(t);
      Eigen::VectorXd out(p);
      for (long j = 0; j < p; ++j) out[E ? long(E[j]) : j] = t[j];
      return out;
    };
    const Map Bm(n, p, q, reinterpret_cast<const long*>(Bp), reinterpret_cast<const long*>(Bi), Bx);
    Eigen::VectorXd bP(p);
    for (long a = 0; a < p; ++a) bP[a] = b[P[a]];
    lp = solve_normal(bP);
    for (int refine = 0; refine < 2; ++refine) {
      const Eigen::VectorXd res = bP - Bm.transpose() * (Bm * lp);
      lp += solve_normal(res);
    }
    u = Bm * lp;
    ok = lp.allFinite() && u.allFinite();
  }
  return ok;
}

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
