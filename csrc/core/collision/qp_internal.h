// The parts of the projection QP's solver (qp.h) that its files share: the Lawson-Hanson NNLS
// on the normalized problem (qp_nnls.cpp) and the solve on a working set (qp_polish.cpp), both
// called by solve_projection_qp (qp.cpp).
#pragma once

#include <Eigen/Dense>
#include <vector>

#include "core/collision/qp.h"

namespace diffcloth::collision::detail {

// The work of one nnls call (QPResult's changes, started and reused).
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

// Lawson-Hanson NNLS in normal-equation form: min_{y>=0} |E y - f|^2 given
// H = E^T E = A A^T + g g^T (A sparse, one unit-norm row per constraint) and g = E^T f.
// Columns of A A^T are formed when a constraint enters the working set, never all of it.
// `warm`: indices to start the working set from (dependent ones and those that would get a
// non-positive coefficient are left out). Returns the number of outer iterations; `converged`
// is false when the limit was hit, or when the residual |E y - f|^2 = 1 - g^T y, which only
// falls, drops below `min_residual` (then the caller's problem counts as infeasible).
// `work` counts what it did (NNLSWork).
int nnls(const SparseRowMatrix& A, const Eigen::VectorXd& g, const std::vector<long>& warm,
         const NNLSStart& start, int max_outer, double min_residual, Eigen::VectorXd& y,
         std::vector<char>& passive, bool& converged, NNLSWork& work);

// The equality-constrained problem on a working set P (rows of A): min |u| s.t. A_P u = b_P,
// i.e. lambda_P = (A_P A_P^T)^-1 b_P and u = A_P^T lambda_P. Uses the R factor of a sparse QR
// of A_P^T (A_P^T E = Q R, Q discarded) and two corrections from the residual (corrected
// semi-normal equations, as accurate as applying Q). Returns false when SPQR fails or finds
// A_P rank deficient; then `dependent` (if given) holds the positions in P that SPQR moved
// behind the rank.
bool working_set_solve(const SparseRowMatrix& A, const Eigen::VectorXd& b,
                       const std::vector<long>& P, Eigen::VectorXd& lp, Eigen::VectorXd& u,
                       std::vector<long>* dependent = nullptr);

}  // namespace diffcloth::collision::detail
