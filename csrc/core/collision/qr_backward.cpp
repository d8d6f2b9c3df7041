#include "core/collision/qr_backward.h"

#include <SuiteSparseQR.hpp>

#include <algorithm>
#include <cmath>
#include <limits>
#include <chrono>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/collision/cholmod_workspace.h"
#include "core/collision/stats.h"
#include "core/collision/union_find.h"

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

// The columns of B = W^-1/2 G_A^T that share no row with the others form a diagonal block of
// B (after permutation), and the QR of B is the QR of each block: the active constraints split
// into groups linked by common variables.
std::vector<std::vector<long>> independent_blocks(const SparseRowMatrix& G,
                                                  const std::vector<long>& act, long n) {
  const long k = long(act.size());
  if (k <= 1) return std::vector<std::vector<long>>(size_t(k), std::vector<long>{0});
  std::vector<long> parent(k), first(n, -1);
  for (long j = 0; j < k; ++j) parent[j] = j;
  for (long j = 0; j < k; ++j)
    for (SparseRowMatrix::InnerIterator it(G, act[j]); it; ++it) {
      long& f = first[it.col()];
      if (f < 0) {
        f = j;
      } else {
        const long a = union_find_root(parent, j), b = union_find_root(parent, f);
        if (a != b) parent[std::max(a, b)] = std::min(a, b);
      }
    }
  std::vector<long> slot(k, -1);
  std::vector<std::vector<long>> blocks;
  for (long j = 0; j < k; ++j) {
    const long root = union_find_root(parent, j);
    if (slot[root] < 0) slot[root] = long(blocks.size()), blocks.emplace_back();
    blocks[slot[root]].push_back(j);
  }
  return blocks;
}

// One block's factorization B P = Q [R11 R12; 0 0] (R11 r x r), as the pieces the adjoint
// needs: the column order P, c = (Q^T y)[0:r] and R = [R11 R12].
struct BlockQR {
  long rank = 0;
  std::vector<long> perm;             // block column order, leading `rank` independent
  Eigen::VectorXd c;                  // (rank,)
  Eigen::MatrixXd dense_r;            // dense route: rank x k
  Eigen::SparseMatrix<double, Eigen::ColMajor, long> sparse_r;  // sparse route: rank x k
  enum class Route { Dense, Sparse, Solved } route = Route::Dense;  // Solved: c = mu1, rank = k
};

// Below this many flops (ne k^2) a dense column-pivoted Householder QR beats SPQR's fixed cost.
constexpr long kDenseQRFlops = 24000;

// SPQR's default rank tolerance, 20 (ne + k) eps max column norm, used by both routes.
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

BlockQR sparse_block_qr(cholmod_sparse* B, cholmod_dense* Y, cholmod_common* cc) {
  const long k = long(B->ncol);
  cholmod_dense* C = nullptr;
  cholmod_sparse* R = nullptr;
  SuiteSparse_long* E = nullptr;
  const SuiteSparse_long r =
      SuiteSparseQR<double>(SPQR_ORDERING_DEFAULT, SPQR_DEFAULT_TOL, k, B, Y, &C, &R, &E, cc);
  if (r < 0 || !C || !R) {
    cholmod_l_free_dense(&C, cc);
    cholmod_l_free_sparse(&R, cc);
    if (E) cholmod_l_free(k, sizeof(SuiteSparse_long), E, cc);
    throw std::runtime_error("qr_backward: SPQR failed (status " + std::to_string(cc->status) +
                             ")");
  }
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
  cholmod_l_free_dense(&C, cc);
  cholmod_l_free_sparse(&R, cc);
  if (E) cholmod_l_free(k, sizeof(SuiteSparse_long), E, cc);
  return out;
}

// Reverse Cuthill-McKee order of a symmetric pattern given as adjacency lists (CSR, no
// diagonal): breadth-first from a pseudo-peripheral node of each component (one George-Liu
// step), neighbours by increasing degree, then reversed. It keeps the envelope (the band under the first entry of
// each row) small. Returns perm with perm[new] = old.
std::vector<long> reverse_cuthill_mckee(long k, const std::vector<long>& ap,
                                        const std::vector<long>& ai) {
  std::vector<long> perm, degree(k), nbr, order, level(k, -1);
  perm.reserve(size_t(k));
  std::vector<char> done(k, 0);
  for (long v = 0; v < k; ++v) degree[v] = ap[v + 1] - ap[v];
  // Breadth-first from root over the nodes not done; returns the depth, `order` the visit
  // order (neighbours by increasing degree). `level` is reset afterwards.
  auto bfs = [&](long root) {
    order.clear();
    order.push_back(root);
    level[root] = 0;
    for (size_t head = 0; head < order.size(); ++head) {
      const long v = order[head];
      nbr.clear();
      for (long q = ap[v]; q < ap[v + 1]; ++q) {
        const long u = ai[q];
        if (!done[u] && level[u] < 0) level[u] = level[v] + 1, nbr.push_back(u);
      }
      for (size_t a = 1; a < nbr.size(); ++a)  // insertion sort by degree: lists are short
        for (size_t b = a; b > 0 && degree[nbr[b]] < degree[nbr[b - 1]]; --b)
          std::swap(nbr[b], nbr[b - 1]);
      order.insert(order.end(), nbr.begin(), nbr.end());
    }
    const long depth = level[order.back()];
    return depth;
  };
  auto reset = [&]() {
    for (long v : order) level[v] = -1;
  };
  for (long start = 0; start < k; ++start) {
    if (done[start]) continue;
    // From a lowest-degree node not yet ordered (a block is one component, so this is its
    // lowest), then once more from the lowest-degree node of the last level reached (one
    // George-Liu step towards a pseudo-peripheral root).
    long root = start;
    for (long v = start; v < k; ++v)
      if (!done[v] && degree[v] < degree[root]) root = v;
    const long depth = bfs(root);
    long cand = -1;
    for (size_t q = order.size(); q-- > 0 && level[order[q]] == depth;)
      if (cand < 0 || degree[order[q]] < degree[cand]) cand = order[q];
    reset();
    bfs(cand);
    for (long v : order) done[v] = 1;
    reset();
    perm.insert(perm.end(), order.rbegin(), order.rend());
  }
  return perm;
}

// Cholesky QR of a block B (ne x k, CSC): R^T R = P^T B^T B P, factored as a dense envelope
// (profile) Cholesky in reverse Cuthill-McKee order, so R is B's QR factor up to the signs of
// its rows, and mu1 = R^-1 Q^T y solves the semi-normal equations B^T B mu1 = B^T y, with one
// correction step (corrected semi-normal equations: as accurate as the Householder route while
// cond(B) is far below 1/sqrt(eps)). It cannot reveal rank, so it returns false (and the caller
// takes SPQR) unless every pivot is positive and every |R_jj| clears SPQR's rank tolerance by
// a wide margin; then out.c = mu1 in the block's column order.
bool cholesky_block_qr(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                       const std::vector<double>& Bx, const Eigen::VectorXd& y, BlockQR& out) {
  const long nnz = Bp[k];
  // Scratch kept per thread: these calls come in thousands, and fresh buffers of this size
  // cost more in page faults than the arithmetic.
  struct Scratch {
    std::vector<long> rp, rc, next, lead, Sp, Si, mark, pattern, ap, ai, inv, first, off;
    std::vector<double> rv, Sx, acc, L, inv_diag;
  };
  thread_local Scratch scratch;
  Scratch& w = scratch;  // one thread-local lookup, not one per access in the loops below
  auto &rp = w.rp, &rc = w.rc, &next = w.next, &lead = w.lead, &Sp = w.Sp, &Si = w.Si;
  auto &mark = w.mark;
  auto &pattern = w.pattern, &ap = w.ap, &ai = w.ai, &inv = w.inv, &first = w.first;
  auto &off = w.off;
  auto &rv = w.rv, &Sx = w.Sx, &acc = w.acc, &L = w.L, &inv_diag = w.inv_diag;
  // The rows of B (CSR), each sorted by column.
  rp.assign(ne + 1, 0);
  rc.resize(nnz);
  rv.resize(nnz);
  for (long q = 0; q < nnz; ++q) ++rp[Bi[q] + 1];
  for (long e = 0; e < ne; ++e) rp[e + 1] += rp[e];
  next.assign(rp.begin(), rp.end() - 1);
  for (long j = 0; j < k; ++j)
    for (long q = Bp[j]; q < Bp[j + 1]; ++q) rc[next[Bi[q]]] = j, rv[next[Bi[q]]++] = Bx[q];
  // Rows with the same pattern (the x, y and z of a vertex, up to three) go together below.
  lead.resize(ne);
  for (long e = 0; e < ne; ++e) {
    const long len = rp[e + 1] - rp[e];
    const bool same = e > 0 && e - lead[e - 1] < 3 && len == rp[e] - rp[e - 1] &&
                      std::equal(rc.begin() + rp[e], rc.begin() + rp[e + 1], rc.begin() + rp[e - 1]);
    lead[e] = same ? lead[e - 1] : e;
  }
  // The lower triangle of S = B^T B, column by column (rows unsorted within a column). A group's
  // entries left of column j were used by earlier columns: `next` skips them.
  Sp.assign(k + 1, 0);
  mark.assign(k, -1);
  acc.assign(k, 0.0);
  Si.clear();
  Sx.clear();
  next.assign(rp.begin(), rp.end() - 1);
  double max_col_norm = 0;
  for (long j = 0; j < k; ++j) {
    pattern.clear();
    for (long q = Bp[j]; q < Bp[j + 1];) {
      // Column j holds every row of a group (they share the pattern), consecutively.
      const long e0 = lead[Bi[q]];
      double b[3];
      int size = 0;
      while (q < Bp[j + 1] && lead[Bi[q]] == e0) b[size++] = Bx[q++];
      const long base = rp[e0], len = rp[e0 + 1] - base;
      for (long t = next[e0]++ - base; t < len; ++t) {
        const long l = rc[base + t];
        double v = b[0] * rv[base + t];
        for (int d = 1; d < size; ++d) v += b[d] * rv[rp[e0 + d] + t];
        if (mark[l] != j) mark[l] = j, acc[l] = 0, pattern.push_back(l);
        acc[l] += v;
      }
    }
    for (long l : pattern) Si.push_back(l), Sx.push_back(acc[l]);
    Sp[j + 1] = long(Si.size());
    max_col_norm = std::max(max_col_norm, std::sqrt(acc[j]));
  }
  // Its adjacency, the order, and the envelope: row i of L spans columns first[i]..i.
  ap.assign(k + 1, 0);
  for (long j = 0; j < k; ++j)
    for (long q = Sp[j]; q < Sp[j + 1]; ++q)
      if (Si[q] != j) ++ap[j + 1], ++ap[Si[q] + 1];
  for (long j = 0; j < k; ++j) ap[j + 1] += ap[j];
  ai.resize(size_t(ap[k]));
  next.assign(ap.begin(), ap.end() - 1);
  for (long j = 0; j < k; ++j)
    for (long q = Sp[j]; q < Sp[j + 1]; ++q)
      if (Si[q] != j) ai[next[j]++] = Si[q], ai[next[Si[q]]++] = j;
  const std::vector<long> perm = reverse_cuthill_mckee(k, ap, ai);
  inv.resize(k);
  first.resize(k);
  off.assign(k + 1, 0);
  for (long i = 0; i < k; ++i) inv[perm[i]] = i;
  for (long i = 0; i < k; ++i) {
    long f = i;
    for (long q = ap[perm[i]]; q < ap[perm[i] + 1]; ++q) f = std::min(f, inv[ai[q]]);
    first[i] = f;
    off[i + 1] = off[i] + (i - f + 1);
  }
  L.assign(size_t(off[k]), 0.0);
  auto at = [&](long i, long j) -> double& { return L[size_t(off[i] + j - first[i])]; };
  for (long j = 0; j < k; ++j)
    for (long q = Sp[j]; q < Sp[j + 1]; ++q) {
      const long a = inv[Si[q]], b = inv[j];
      at(std::max(a, b), std::min(a, b)) = Sx[q];
    }
  // Row-by-row (bordering) Cholesky inside the envelope: L(i, j) = (S(i, j) - L(i, :j) .
  // L(j, :j)) / L(j, j).
  using Seg = Eigen::Map<const Eigen::VectorXd>;
  const double tol = 1e3 * rank_tolerance(ne, k, max_col_norm);
  inv_diag.resize(k);
  for (long i = 0; i < k; ++i) {
    double* Li = &L[size_t(off[i])];
    const long fi = first[i];
    for (long j = fi; j < i; ++j) {
      const double* Lj = &L[size_t(off[j])] - first[j];  // Lj[c] = L(j, c)
      const double* a = Li - fi;                          // a[c] = L(i, c)
      const long f = std::max(fi, first[j]);
      // The last term, L(i, j-1), is the one just computed: the rest is summed first (eight
      // independent partial sums), so that only one multiply-add waits for it.
      double s[8] = {0, 0, 0, 0, 0, 0, 0, 0};
      const long last = j - 1;
      long c = f;
      for (; c + 8 <= last; c += 8)
        for (int u = 0; u < 8; ++u) s[u] += a[c + u] * Lj[c + u];
      for (; c < last; ++c) s[0] += a[c] * Lj[c];
      double t = Li[j - fi] - (((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7])));
      if (last >= f) t -= a[last] * Lj[last];
      Li[j - fi] = t * inv_diag[j];
    }
    const double d = Li[i - fi] - Seg(Li, i - fi).squaredNorm();
    if (!(d > 0) || !(std::sqrt(d) > tol)) return false;
    Li[i - fi] = std::sqrt(d);
    inv_diag[i] = 1 / Li[i - fi];
  }
  auto solve_normal = [&](Eigen::VectorXd& v) {  // v <- (B^T B)^-1 v, in block column order
    Eigen::VectorXd t(k);
    for (long i = 0; i < k; ++i) t[i] = v[perm[i]];
    for (long i = 0; i < k; ++i) {  // L t' = t
      const double* Li = &L[size_t(off[i])];
      const long fi = first[i];
      t[i] = (t[i] - Seg(Li, i - fi).dot(t.segment(fi, i - fi))) / Li[i - fi];
    }
    for (long i = k - 1; i >= 0; --i) {  // L^T t'' = t'
      const double* Li = &L[size_t(off[i])];
      t[i] /= Li[i - first[i]];
      for (long c = first[i]; c < i; ++c) t[c] -= Li[c - first[i]] * t[i];
    }
    for (long i = 0; i < k; ++i) v[perm[i]] = t[i];
  };
  Eigen::VectorXd mu = Eigen::VectorXd::Zero(k), r = y, v(k);
  for (int pass = 0; pass < 2; ++pass) {  // solve, then one correction on the residual
    for (long j = 0; j < k; ++j) {
      double t = 0;
      for (long q = Bp[j]; q < Bp[j + 1]; ++q) t += Bx[q] * r[Bi[q]];
      v[j] = t;
    }
    solve_normal(v);
    mu += v;
    r = y;
    for (long j = 0; j < k; ++j)
      for (long q = Bp[j]; q < Bp[j + 1]; ++q) r[Bi[q]] -= Bx[q] * mu[j];
  }
  if (!mu.allFinite()) return false;
  out.route = BlockQR::Route::Solved;
  out.rank = k;
  out.perm.resize(k);
  for (long j = 0; j < k; ++j) out.perm[j] = j;
  out.c = std::move(mu);
  return true;
}

// mu1 = R11^-1 c and t = R11^-1 R12 lambda2 (paper eq. 21), on either route.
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
  out.active = long(act.size());
  Eigen::VectorXd p = y;  // becomes (I - Q Q^T) y
  long rank = 0;
  std::vector<long> row_of(n, -1), used;
  for (const std::vector<long>& block : independent_blocks(G, act, n)) {
    if (block.size() == 1) {  // one column b: R = |b|, mu = b^T y / |b|^2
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
    const long k = long(block.size());
    used.clear();
    long nnz = 0;
    for (long j : block)
      for (SparseRowMatrix::InnerIterator it(G, act[j]); it; ++it, ++nnz)
        if (row_of[it.col()] < 0) row_of[it.col()] = 0, used.push_back(it.col());
    std::sort(used.begin(), used.end());
    const long ne = long(used.size());
    for (long e = 0; e < ne; ++e) row_of[used[e]] = e;

    BlockQR f;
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
    if (ne * k * k <= kDenseQRFlops) {
      Eigen::MatrixXd Bd = Eigen::MatrixXd::Zero(ne, k);
      for (long j = 0; j < k; ++j)
        for (long q = Bp[j]; q < Bp[j + 1]; ++q) Bd(Bi[q], j) = Bx[q];
      f = dense_block_qr(Bd, yb);
    } else if (!cholesky_block_qr(ne, k, Bp, Bi, Bx, yb, f)) {
      cholmod_common* cc = cholmod_workspace();
      cholmod_sparse* B = cholmod_l_allocate_sparse(ne, k, nnz, 1, 1, 0, CHOLMOD_REAL, cc);
      cholmod_dense* Y = cholmod_l_allocate_dense(ne, 1, ne, CHOLMOD_REAL, cc);
      if (!B || !Y) {
        cholmod_l_free_sparse(&B, cc);
        cholmod_l_free_dense(&Y, cc);
        throw std::runtime_error("qr_backward: CHOLMOD could not allocate " +
                                 std::to_string(ne) + " x " + std::to_string(k));
      }
      std::copy(Bp.begin(), Bp.end(), static_cast<SuiteSparse_long*>(B->p));
      std::copy(Bi.begin(), Bi.end(), static_cast<SuiteSparse_long*>(B->i));
      std::copy(Bx.begin(), Bx.end(), static_cast<double*>(B->x));
      std::copy(yb.data(), yb.data() + ne, static_cast<double*>(Y->x));
      try {
        f = sparse_block_qr(B, Y, cc);
      } catch (...) {
        cholmod_l_free_sparse(&B, cc);
        cholmod_l_free_dense(&Y, cc);
        throw;
      }
      cholmod_l_free_sparse(&B, cc);
      cholmod_l_free_dense(&Y, cc);
    }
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
  record_backward({BackwardKind::QR, rank, n, seconds_since(t0)});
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
