// Exact active-set solver for the impact-zone projection QP
//
//     min_z 1/2 (z - x)^T W (z - x)   s.t.   G z + h >= 0,   W = diag(mass) > 0.
//
// With u = W^1/2 (z - x) and A = G W^-1/2 this is the least-distance problem
// min |u| s.t. A u >= -(G x + h), solved by Lawson-Hanson NNLS (which keeps the working set
// linearly independent, so duplicate and dependent constraints are fine), then polished on the
// final working set with the R factor of a sparse QR (SPQR) and corrected semi-normal
// equations. Multipliers satisfy W (z - x) = G^T lambda >= 0.
#pragma once

#include <Eigen/Dense>
#include <Eigen/Sparse>
#include <vector>

namespace diffcloth::collision {

using SparseRowMatrix = Eigen::SparseMatrix<double, Eigen::RowMajor, long>;

struct QPOptions {
  int max_iterations = 0;  // outer NNLS iterations; 0 means 3 m + 20
  // Constraints (rows of G) expected to be active, e.g. from a previous solve of a smaller
  // problem. NNLS starts from the largest independent subset with positive multipliers. z is
  // the same with or without it (the QP is strictly convex); only when the active constraints
  // are dependent may the multipliers be another valid set.
  std::vector<long> warm_start;
  // A problem whose exact solution would move z (in the W norm) by more than this many times
  // its largest violation (also in the W norm) is reported as infeasible, as soon as the
  // solver's monotone bound shows it: such constraints nearly contradict each other, and the
  // active-set method would spend thousands of iterations on a result of no physical use.
  double max_move_ratio = 1e6;
};

struct QPResult {
  Eigen::VectorXd z;       // (n,)
  Eigen::VectorXd lambda;  // (m,), >= 0
  bool converged = false;
  bool feasible = true;
  // The solution is a strict optimum: the working set is independent (its polish is exact),
  // its multipliers are positive and every other constraint is inactive, each by a margin.
  // That working set is then the optimum's unique active set, which an active-set solve from
  // any start ends on, and z and lambda (computed from that set alone) are the same to the
  // bit. Otherwise (dependent constraints, some left out of the working set and violated by
  // the solver's tolerance, or weakly active ones) the working set, hence the last digits of
  // z, may depend on the start.
  bool strict = false;
  int iterations = 0;              // outer iterations of the active-set method
  long changes = 0;                // constraints that entered or left its working set one at a time
  long started = 0;                // warm-start constraints kept in the first working set
  double max_violation = 0;        // max(0, -(G z + h)) relative to the problem scale
  double max_complementarity = 0;  // max lambda_i |G z + h|_i relative to the problem scale
};

// Throws std::invalid_argument on malformed input. An infeasible problem is reported through
// result.feasible = false (z = x then); callers decide whether that is an error.
QPResult solve_projection_qp(const Eigen::VectorXd& x, const Eigen::VectorXd& mass,
                             const SparseRowMatrix& G, const Eigen::VectorXd& h,
                             const QPOptions& options = {});

}  // namespace diffcloth::collision
