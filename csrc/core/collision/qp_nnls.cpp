// Lawson-Hanson NNLS of the projection QP's normalized problem (qp_internal.h): the active-set
// iterations, the warm start and the swaps of nearly dependent constraints.
#include <Eigen/Sparse>
#include <algorithm>
#include <cmath>
#include <vector>

#include "core/collision/qp_internal.h"
#include "core/collision/qp_working_set.h"

namespace diffcloth::collision::detail {

namespace {

// A dependent constraint is a member's near copy when the other members' coefficients in its
// combination sum to at most this fraction of that member's.
constexpr double kSwapOthers = 0.25;

using SparseColMatrix = Eigen::SparseMatrix<double, Eigen::ColMajor, long>;

}  // namespace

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

}  // namespace diffcloth::collision::detail
