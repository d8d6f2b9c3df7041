#include "core/collision/block_qr.h"

#include <SuiteSparseQR.hpp>
#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include "core/collision/cholmod_workspace.h"
#include "core/collision/envelope_cholesky.h"
#include "core/collision/union_find.h"

namespace diffcloth::collision {

Blocks independent_blocks(const SparseRowMatrix& G, const std::vector<long>& act, long n) {
  const long k = long(act.size());
  Blocks out;
  out.members.resize(size_t(k));
  for (long j = 0; j < k; ++j) out.members[j] = j;
  if (k <= 1) {
    out.start = k == 0 ? std::vector<long>{0} : std::vector<long>{0, k};
    return out;
  }
  std::vector<long> parent(k), first(n, -1);
  for (long j = 0; j < k; ++j) parent[j] = j;
  for (long j = 0; j < k; ++j) {
    long rj = j, last = -1;  // j's root, kept current; the x, y, z of a vertex repeat `f`
    for (SparseRowMatrix::InnerIterator it(G, act[j]); it; ++it) {
      long& f = first[it.col()];
      if (f < 0) {
        f = j;
      } else if (f != last) {
        last = f;
        const long rf = union_find_root(parent, f);
        if (rf < rj)
          parent[rj] = rf, rj = rf;
        else if (rf > rj)
          parent[rf] = rj;
      }
    }
  }
  // Blocks in the order of their first member (a root is its block's smallest member), then a
  // counting sort of the members by block.
  std::vector<long>& slot = first;
  slot.assign(size_t(k), -1);
  long nb = 0;
  for (long j = 0; j < k; ++j) {
    const long root = union_find_root(parent, j);
    if (slot[root] < 0) slot[root] = nb++;
    parent[j] = root;
  }
  out.start.assign(size_t(nb + 1), 0);
  for (long j = 0; j < k; ++j) ++out.start[slot[parent[j]] + 1];
  for (long b = 0; b < nb; ++b) out.start[b + 1] += out.start[b];
  std::vector<long> next(out.start.begin(), out.start.end() - 1);
  for (long j = 0; j < k; ++j) out.members[next[slot[parent[j]]]++] = j;
  return out;
}

double rank_tolerance(long ne, long k, double max_col_norm) {
  return 20.0 * double(ne + k) * std::numeric_limits<double>::epsilon() * max_col_norm;
}

BlockQR dense_block_qr(const Eigen::MatrixXd& B, const Eigen::VectorXd& y) {
  BlockQR out;
  const long ne = B.rows(), k = B.cols();
  Eigen::ColPivHouseholderQR<Eigen::MatrixXd> qr(B);
  const double max_norm = B.colwise().norm().maxCoeff();
  const double tol = rank_tolerance(ne, k, max_norm);
  const auto& QR = qr.matrixQR();
  long r = 0;
  while (r < std::min(ne, k) && std::abs(QR(r, r)) > tol) ++r;
  out.rank = r;
  out.perm.resize(k);
  for (long j = 0; j < k; ++j) out.perm[j] = qr.colsPermutation().indices()[j];
  out.c = (qr.householderQ().adjoint() * y).head(r);
  out.dense_r = QR.topRows(r).triangularView<Eigen::Upper>();
  return out;
}

BlockQR sparse_block_qr(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                        const std::vector<double>& Bx, const Eigen::VectorXd& y) {
  cholmod::LongCommon& cc = cholmod_workspace();
  const cholmod::LongSparse B = cholmod::allocate_sparse(cc, ne, k, Bp[k]);
  const cholmod::LongDense Y = cholmod::allocate_dense(cc, ne, 1);
  if (!B || !Y)
    throw std::runtime_error("qr_backward: CHOLMOD could not allocate " + std::to_string(ne) +
                             " x " + std::to_string(k));
  std::copy(Bp.begin(), Bp.begin() + k + 1, static_cast<SuiteSparse_long*>(B->p));
  std::copy(Bi.begin(), Bi.begin() + Bp[k], static_cast<SuiteSparse_long*>(B->i));
  std::copy(Bx.begin(), Bx.begin() + Bp[k], static_cast<double*>(B->x));
  std::copy(y.data(), y.data() + ne, static_cast<double*>(Y->x));
  cholmod::LongDense C = cc.own<cholmod_dense>();
  cholmod::LongSparse R = cc.own<cholmod_sparse>();
  cholmod::LongPermutation E = cc.own_array<SuiteSparse_long>(size_t(k));
  const SuiteSparse_long r =
      SuiteSparseQR<double>(SPQR_ORDERING_DEFAULT, SPQR_DEFAULT_TOL, k, B.get(), Y.get(),
                            cholmod::out(C), cholmod::out(R), cholmod::out(E), cc.get());
  if (r < 0 || !C || !R)
    throw std::runtime_error("qr_backward: SPQR failed (status " + std::to_string(cc->status) +
                             ")");
  BlockQR out;
  out.route = BlockQR::Route::Sparse;
  out.rank = r;
  out.perm.resize(k);
  for (long j = 0; j < k; ++j) out.perm[j] = E ? long(E[j]) : j;
  out.c = Eigen::Map<Eigen::VectorXd>(static_cast<double*>(C->x), r);
  // The leading r rows of R (R is e x k in CSC, columns sorted), kept sparse.
  out.sparse_r.resize(r, k);
  auto* Rp = static_cast<SuiteSparse_long*>(R->p);
  auto* Ri = static_cast<SuiteSparse_long*>(R->i);
  auto* Rx = static_cast<double*>(R->x);
  std::vector<Eigen::Triplet<double, long>> trip;
  trip.reserve(size_t(Rp[k]));
  for (long j = 0; j < k; ++j)
    for (SuiteSparse_long q = Rp[j]; q < Rp[j + 1]; ++q)
      if (Ri[q] < r) trip.emplace_back(long(Ri[q]), j, Rx[q]);
  out.sparse_r.setFromTriplets(trip.begin(), trip.end());
  return out;
}

bool cholesky_block_qr(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                       const std::vector<double>& Bx, const Eigen::VectorXd& y, BlockQR& out) {
  thread_local EnvelopeScratch scratch;
  EnvelopeScratch& w = scratch;  // one thread-local lookup
  vertex_groups(ne, k, Bp, Bi, Bx, w);
  envelope_order(k, w);
  // A block whose envelope is nearly dense and large goes to SPQR, which keeps it sparse.
  if (w.panel_off.back() > kMaxPanelEntries) return false;
  assemble_normal_matrix(ne, w);
  double max_diag = 0;
  for (long i = 0; i < k; ++i) max_diag = std::max(max_diag, panel_at(w, i, i));
  auto release = [&w] {  // after a rare large block, do not hold on to its memory
    if (w.X.capacity() > kKeptPanelEntries) decltype(w.X)().swap(w.X);
  };
  if (!envelope_cholesky(k, 1e3 * rank_tolerance(ne, k, std::sqrt(max_diag)), w)) {
    release();
    return false;
  }
  auto &t = w.t, &mu = w.mu, &res = w.res;
  const auto& perm = w.perm;
  t.resize(k);
  mu.assign(k, 0.0);
  res.assign(y.data(), y.data() + ne);
  for (int pass = 0; pass < 2; ++pass) {  // solve, then one correction on the residual
    for (long i = 0; i < k; ++i) {        // t = P^T B^T res
      double s = 0;
      for (long q = Bp[perm[i]]; q < Bp[perm[i] + 1]; ++q) s += Bx[q] * res[Bi[q]];
      t[i] = s;
    }
    envelope_solve(k, w, t);
    for (long i = 0; i < k; ++i) mu[perm[i]] += t[i];
    if (pass == 1) break;
    res.assign(y.data(), y.data() + ne);
    for (long j = 0; j < k; ++j)
      for (long q = Bp[j]; q < Bp[j + 1]; ++q) res[Bi[q]] -= Bx[q] * mu[j];
  }
  release();
  out.c = Eigen::Map<const Eigen::VectorXd>(mu.data(), k);
  if (!out.c.allFinite()) return false;
  out.route = BlockQR::Route::Solved;
  out.rank = k;
  out.perm.resize(k);
  for (long j = 0; j < k; ++j) out.perm[j] = j;
  return true;
}

BlockQR factor_block(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                     const std::vector<double>& Bx, const Eigen::VectorXd& y) {
  if (ne * k * k <= kDenseQRFlops) {
    Eigen::MatrixXd Bd = Eigen::MatrixXd::Zero(ne, k);
    for (long j = 0; j < k; ++j)
      for (long q = Bp[j]; q < Bp[j + 1]; ++q) Bd(Bi[q], j) = Bx[q];
    return dense_block_qr(Bd, y);
  }
  BlockQR f;
  if (cholesky_block_qr(ne, k, Bp, Bi, Bx, y, f)) return f;
  return sparse_block_qr(ne, k, Bp, Bi, Bx, y);
}

void block_solves(const BlockQR& f, Eigen::VectorXd& mu1, Eigen::VectorXd* lam1,
                  const Eigen::VectorXd& lam2) {
  const long r = f.rank, k = long(f.perm.size());
  mu1 = f.c;
  if (f.route == BlockQR::Route::Solved) return;
  if (f.route == BlockQR::Route::Dense) {
    const auto R11 = f.dense_r.leftCols(r).triangularView<Eigen::Upper>();
    R11.solveInPlace(mu1);
    if (lam1 && r < k) {
      Eigen::VectorXd t = f.dense_r.rightCols(k - r) * lam2;
      R11.solveInPlace(t);
      *lam1 += t;
    }
  } else {
    const Eigen::SparseMatrix<double, Eigen::ColMajor, long> R11 = f.sparse_r.leftCols(r);
    R11.triangularView<Eigen::Upper>().solveInPlace(mu1);
    if (lam1 && r < k) {
      Eigen::VectorXd t = f.sparse_r.rightCols(k - r) * lam2;
      R11.triangularView<Eigen::Upper>().solveInPlace(t);
      *lam1 += t;
    }
  }
}

}  // namespace diffcloth::collision
