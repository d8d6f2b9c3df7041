#include "core/collision/qr_backward.h"

#include <SuiteSparseQR.hpp>

#include <algorithm>
#include <chrono>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/collision/cholmod_workspace.h"
#include "core/collision/stats.h"

namespace diffcloth::collision {

namespace {

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

void check_sizes(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                 const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z) {
  if (G.cols() != mass.size() || grad_z.size() != mass.size() || lambda.size() != G.rows())
    throw std::invalid_argument("projection backward: expected mass (n,), grad_z (n,), G (m, n), "
                                "lambda (m,); got n = " + std::to_string(mass.size()) +
                                ", grad_z " + std::to_string(grad_z.size()) + ", G (" +
                                std::to_string(G.rows()) + ", " + std::to_string(G.cols()) +
                                "), lambda " + std::to_string(lambda.size()));
}

}  // namespace

ProjectionAdjoint qr_backward(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                              const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z) {
  check_sizes(mass, G, lambda, grad_z);
  const auto t0 = std::chrono::steady_clock::now();
  const long n = mass.size(), m = G.rows();
  const Eigen::VectorXd inv_sqrt_m = mass.cwiseSqrt().cwiseInverse();
  const Eigen::VectorXd y = grad_z.cwiseProduct(inv_sqrt_m);

  ProjectionAdjoint out;
  out.mu.setZero(m);
  out.lambda_eff.setZero(m);
  const double lam_max = m > 0 ? lambda.cwiseAbs().maxCoeff() : 0.0;
  std::vector<long> act;
  for (long i = 0; i < m; ++i)
    if (lambda[i] > 1e-14 * lam_max && G.row(i).nonZeros() > 0) act.push_back(i);
  const long k = long(act.size());
  out.active = k;
  if (k == 0) {
    out.d_z = y.cwiseProduct(inv_sqrt_m);
    record_backward({BackwardKind::QR, 0, n, seconds_since(t0)});
    return out;
  }

  cholmod_common* cc = cholmod_workspace();
  // Only the ne variables the active constraints touch enter the QR (the other rows of
  // W^-1/2 G_A^T are zero); `used` maps its rows back.
  long nnz = 0;
  std::vector<long> row_of(n, -1), used;
  for (long i : act)
    for (SparseRowMatrix::InnerIterator it(G, i); it; ++it, ++nnz)
      if (row_of[it.col()] < 0) row_of[it.col()] = long(used.size()), used.push_back(it.col());
  const long ne = long(used.size());
  std::sort(used.begin(), used.end());  // an increasing map keeps the columns sorted
  for (long e = 0; e < ne; ++e) row_of[used[e]] = e;
  // B = W^-1/2 G_A^T on those rows, column j from row act[j] of G (row-major rows are sorted by
  // column).
  cholmod_sparse* B = cholmod_l_allocate_sparse(ne, k, nnz, 1, 1, 0, CHOLMOD_REAL, cc);
  cholmod_dense* Y = cholmod_l_allocate_dense(ne, 1, ne, CHOLMOD_REAL, cc);
  if (!B || !Y) {
    cholmod_l_free_sparse(&B, cc);
    cholmod_l_free_dense(&Y, cc);
    throw std::runtime_error("qr_backward: CHOLMOD could not allocate " + std::to_string(n) +
                             " x " + std::to_string(k));
  }
  auto* Bp = static_cast<SuiteSparse_long*>(B->p);
  auto* Bi = static_cast<SuiteSparse_long*>(B->i);
  auto* Bx = static_cast<double*>(B->x);
  long pos = 0;
  for (long j = 0; j < k; ++j) {
    Bp[j] = pos;
    for (SparseRowMatrix::InnerIterator it(G, act[j]); it; ++it) {
      Bi[pos] = row_of[it.col()];
      Bx[pos++] = it.value() * inv_sqrt_m[it.col()];
    }
  }
  Bp[k] = pos;
  auto* Yx = static_cast<double*>(Y->x);
  for (long e = 0; e < ne; ++e) Yx[e] = y[used[e]];

  cholmod_dense* C = nullptr;
  cholmod_sparse* R = nullptr;
  SuiteSparse_long* E = nullptr;
  const SuiteSparse_long r =
      SuiteSparseQR<double>(SPQR_ORDERING_DEFAULT, SPQR_DEFAULT_TOL, k, B, Y, &C, &R, &E, cc);
  if (r < 0 || !C || !R) {
    cholmod_l_free_sparse(&B, cc);
    cholmod_l_free_dense(&Y, cc);
    cholmod_l_free_dense(&C, cc);
    cholmod_l_free_sparse(&R, cc);
    throw std::runtime_error("qr_backward: SPQR failed (status " + std::to_string(cc->status) +
                             ")");
  }
  std::vector<long> perm(k);
  for (long j = 0; j < k; ++j) perm[j] = E ? long(E[j]) : j;

  // The leading r rows of R = [R11 R12] (R is e x k in CSC, columns sorted), kept sparse.
  using SpMat = Eigen::SparseMatrix<double, Eigen::ColMajor, long>;
  SpMat Rtop(r, k);
  {
    auto* Rp = static_cast<SuiteSparse_long*>(R->p);
    auto* Ri = static_cast<SuiteSparse_long*>(R->i);
    auto* Rx = static_cast<double*>(R->x);
    std::vector<Eigen::Triplet<double, long>> trip;
    trip.reserve(size_t(Rp[k]));
    for (long j = 0; j < k; ++j)
      for (SuiteSparse_long q = Rp[j]; q < Rp[j + 1]; ++q)
        if (Ri[q] < r) trip.emplace_back(long(Ri[q]), j, Rx[q]);
    Rtop.setFromTriplets(trip.begin(), trip.end());
  }
  const SpMat R11 = Rtop.leftCols(r);
  Eigen::VectorXd mu1 = Eigen::Map<Eigen::VectorXd>(static_cast<double*>(C->x), r);
  R11.triangularView<Eigen::Upper>().solveInPlace(mu1);

  // Projection onto range(B_1): B_1 mu1; the residual is (I - Q Q^T) y.
  Eigen::VectorXd p = y;
  for (long j = 0; j < r; ++j) {
    const long col = perm[j];
    for (SuiteSparse_long q = Bp[col]; q < Bp[col + 1]; ++q) p[used[Bi[q]]] -= Bx[q] * mu1[j];
  }
  out.d_z = p.cwiseProduct(inv_sqrt_m);
  Eigen::VectorXd lam1(r);
  for (long j = 0; j < r; ++j) lam1[j] = lambda[act[perm[j]]];
  if (r < k) {  // paper eq. 21: lambda1 += R11^-1 R12 lambda2
    Eigen::VectorXd lam2(k - r);
    for (long j = r; j < k; ++j) lam2[j - r] = lambda[act[perm[j]]];
    Eigen::VectorXd t = Rtop.rightCols(k - r) * lam2;
    R11.triangularView<Eigen::Upper>().solveInPlace(t);
    lam1 += t;
  }
  for (long j = 0; j < r; ++j) {
    out.mu[act[perm[j]]] = mu1[j];
    out.lambda_eff[act[perm[j]]] = lam1[j];
  }
  out.rank = r;

  cholmod_l_free_sparse(&B, cc);
  cholmod_l_free_dense(&Y, cc);
  cholmod_l_free_dense(&C, cc);
  cholmod_l_free_sparse(&R, cc);
  if (E) cholmod_l_free(k, sizeof(SuiteSparse_long), E, cc);
  record_backward({BackwardKind::QR, r, n, seconds_since(t0)});
  return out;
}

ProjectionAdjoint kkt_backward(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                               const Eigen::VectorXd& h, const Eigen::VectorXd& z,
                               const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z) {
  check_sizes(mass, G, lambda, grad_z);
  if (h.size() != G.rows() || z.size() != mass.size())
    throw std::invalid_argument("kkt_backward: expected h (m,) and z (n,)");
  const auto t0 = std::chrono::steady_clock::now();
  const long n = mass.size(), m = G.rows();
  const Eigen::MatrixXd Gd = Eigen::MatrixXd(G);
  const Eigen::VectorXd slack = Gd * z + h;
  const double lam_max = m > 0 ? lambda.cwiseAbs().maxCoeff() : 0.0;
  const double slack_scale = 1e-12 * (1 + (m > 0 ? h.cwiseAbs().maxCoeff() : 0.0));

  // K^T = [W, G^T D(lambda); -G, D(G z + h)]; a constraint with lambda = 0 and zero slack would
  // make K singular, its row is decoupled instead (its multiplier carries no gradient).
  Eigen::MatrixXd Kt = Eigen::MatrixXd::Zero(n + m, n + m);
  Kt.topLeftCorner(n, n).diagonal() = mass;
  for (long i = 0; i < m; ++i) {
    const bool active = lambda[i] > 1e-14 * lam_max;
    Kt.block(0, n + i, n, 1) = Gd.row(i).transpose() * (active ? lambda[i] : 0.0);
    Kt.block(n + i, 0, 1, n) = -Gd.row(i);
    Kt(n + i, n + i) = active ? slack[i] : (std::abs(slack[i]) > slack_scale ? slack[i] : 1.0);
  }
  Eigen::VectorXd rhs = Eigen::VectorXd::Zero(n + m);
  rhs.head(n) = grad_z;
  Eigen::PartialPivLU<Eigen::MatrixXd> lu(Kt);
  Eigen::VectorXd a = lu.solve(rhs);
  if (!a.allFinite() || (Kt * a - rhs).norm() > 1e-9 * (1 + rhs.norm()))
    a = Kt.completeOrthogonalDecomposition().solve(rhs);  // dependent active constraints

  ProjectionAdjoint out;
  out.d_z = a.head(n);
  out.mu.setZero(m);
  out.lambda_eff = lambda;
  for (long i = 0; i < m; ++i)
    if (lambda[i] > 1e-14 * lam_max) out.mu[i] = lambda[i] * a[n + i], ++out.active;
  out.rank = n + m;
  record_backward({BackwardKind::KKT, n + m, n, seconds_since(t0)});
  return out;
}

}  // namespace diffcloth::collision
