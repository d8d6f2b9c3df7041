// The projection QP's solve on a working set (qp_internal.h): the R factor of a sparse QR
// (SPQR) and corrected semi-normal equations.
#include <SuiteSparseQR.hpp>
#include <vector>

#include "core/collision/cholmod_workspace.h"
#include "core/collision/qp_internal.h"

namespace diffcloth::collision::detail {

bool working_set_solve(const SparseRowMatrix& A, const Eigen::VectorXd& b,
                       const std::vector<long>& P, Eigen::VectorXd& lp, Eigen::VectorXd& u,
                       std::vector<long>* dependent) {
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

}  // namespace diffcloth::collision::detail
