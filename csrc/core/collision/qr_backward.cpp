#include "core/collision/qr_backward.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/collision/block_qr.h"
#include "core/collision/stats.h"

namespace diffcloth::collision {

namespace {

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

void check_sizes(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                 const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z) {
  if (G.cols() != mass.size() || grad_z.size() != mass.size() || lambda.size() != G.rows())
    throw std::invalid_argument(
        "projection backward: expected mass (n,), grad_z (n,), G (m, n), "
        "lambda (m,); got n = " +
        std::to_string(mass.size()) + ", grad_z " + std::to_string(grad_z.size()) + ", G (" +
        std::to_string(G.rows()) + ", " + std::to_string(G.cols()) + "), lambda " +
        std::to_string(lambda.size()));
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
  const bool compressed = G.isCompressed();
  act.resize(size_t(m));
  long n_act = 0;
  for (long i = 0; i < m; ++i) {  // no branch: most rows of a zone are inactive, at random
    const long nz =
        compressed ? G.outerIndexPtr()[i + 1] - G.outerIndexPtr()[i] : G.innerNonZeroPtr()[i];
    act[size_t(n_act)] = i;
    n_act += (lambda[i] > 1e-14 * lam_max) & (nz > 0);
  }
  act.resize(size_t(n_act));
  out.active = long(act.size());
  Eigen::VectorXd p = y;  // becomes (I - Q Q^T) y
  long rank = 0;
  std::vector<long> row_of(n, -1), used;
  const Blocks blocks = independent_blocks(G, act, n);
  for (size_t blk = 0; blk + 1 < blocks.start.size(); ++blk) {
    const long* const block = blocks.members.data() + blocks.start[blk];
    const long k = blocks.start[blk + 1] - blocks.start[blk];
    if (k == 1) {  // one column b: R = |b|, mu = b^T y / |b|^2
      const long i = act[block[0]];
      double bb = 0, by = 0;
      long ne = 0;
      for (SparseRowMatrix::InnerIterator it(G, i); it; ++it, ++ne) {
        const double b = it.value() * inv_sqrt_m[it.col()];
        bb += b * b;
        by += b * y[it.col()];
      }
      if (std::sqrt(bb) <= rank_tolerance(ne, 1, std::sqrt(bb))) continue;
      const double mu = by / bb;
      for (SparseRowMatrix::InnerIterator it(G, i); it; ++it)
        p[it.col()] -= it.value() * inv_sqrt_m[it.col()] * mu;
      out.mu[i] = mu;
      out.lambda_eff[i] = lambda[i];
      ++rank;
      continue;
    }
    // B = W^-1/2 G_A^T on the ne variables the block's constraints touch (the other rows are
    // zero); `used` maps its rows back, in increasing order so that columns stay sorted.
    used.clear();
    long nnz = 0;
    for (long j = 0; j < k; ++j)
      for (SparseRowMatrix::InnerIterator it(G, act[block[j]]); it; ++it, ++nnz)
        if (row_of[it.col()] < 0) row_of[it.col()] = 0, used.push_back(it.col());
    const long ne = long(used.size());
    if (ne * 16 >= n) {  // most of the zone: one pass over its variables beats a sort
      used.clear();
      for (long e = 0; e < n; ++e)
        if (row_of[e] == 0) used.push_back(e);
    } else {
      std::sort(used.begin(), used.end());
    }
    for (long e = 0; e < ne; ++e) row_of[used[e]] = e;

    std::vector<long> Bp(k + 1), Bi(nnz);
    std::vector<double> Bx(nnz);
    long pos = 0;
    for (long j = 0; j < k; ++j) {
      Bp[j] = pos;
      for (SparseRowMatrix::InnerIterator it(G, act[block[j]]); it; ++it, ++pos) {
        Bi[pos] = row_of[it.col()];
        Bx[pos] = it.value() * inv_sqrt_m[it.col()];
      }
    }
    Bp[k] = pos;
    Eigen::VectorXd yb(ne);
    for (long e = 0; e < ne; ++e) yb[e] = y[used[e]];
    const BlockQR f = factor_block(ne, k, Bp, Bi, Bx, yb);
    for (long e : used) row_of[e] = -1;

    const long r = f.rank;
    Eigen::VectorXd lam1(r), lam2(k - r), mu1;
    for (long j = 0; j < r; ++j) lam1[j] = lambda[act[block[f.perm[j]]]];
    for (long j = r; j < k; ++j) lam2[j - r] = lambda[act[block[f.perm[j]]]];
    block_solves(f, mu1, &lam1, lam2);
    // Projection onto range(B_1): p -= B_1 mu1.
    for (long j = 0; j < r; ++j) {
      const long col = f.perm[j];
      for (long q = Bp[col]; q < Bp[col + 1]; ++q) p[used[Bi[q]]] -= Bx[q] * mu1[j];
      out.mu[act[block[col]]] = mu1[j];
      out.lambda_eff[act[block[col]]] = lam1[j];
    }
    rank += r;
  }
  out.d_z = p.cwiseProduct(inv_sqrt_m);
  out.rank = rank;
  if (recording()) record_backward({BackwardKind::QR, rank, n, seconds_since(t0)});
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
  if (recording()) record_backward({BackwardKind::KKT, n + m, n, seconds_since(t0)});
  return out;
}

}  // namespace diffcloth::collision
