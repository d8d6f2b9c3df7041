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
#include <memory>
#include <vector>

namespace diffcloth::collision {

using SparseRowMatrix = Eigen::SparseMatrix<double, Eigen::RowMajor, long>;

// The Cholesky factor of an active-set solve's final working set, kept so that a later solve
// of a larger problem (the same constraints and x, more constraints) starts from it in place
// instead of factoring the set again: H = A_P A_P^T + g_P g_P^T of the normalized problem
// (qp.cpp), whose only dependence on the other constraints is the scale s of g (the deepest
// violation), corrected by a rank-one update.
struct WorkingSetFactor {
  std::vector<long> rows;  // the working set's constraints (rows of G), in factor order
  // its leading rows.size() square block: the lower factor (shared: a later solve, and a
  // view of the factor with its rows renumbered, read it without a copy)
  std::shared_ptr<const Eigen::MatrixXd> L;
  double scale = 0;  // s of the solve that built it
};

struct QPOptions {
  int max_iterations = 0;  // outer NNLS iterations; 0 means 3 m + 20
  // Constraints (rows of G) expected to be active, e.g. from a previous solve of a smaller
  // problem. NNLS starts from the largest independent subset with positive multipliers. z is
  // the same with or without it (the QP is strictly convex); only when the active constraints
  // are dependent may the multipliers be another valid set.
  std::vector<long> warm_start;
  // The leading entries of warm_start that are a start by themselves (e.g. the previous
  // solution's active set, before constraints guessed to join it): when the least-squares
  // coefficients of the whole warm set are not all positive, the start falls back to these
  // before members are dropped one by one.
  long warm_prefix = 0;
  // A factor of an earlier solve (same x, its constraints among these rows), used for the
  // members of warm_start it holds; those it holds that are not in warm_start are ignored.
  // Changes only the work (the start's working set is the same but for rounding in the
  // dependence test).
  const WorkingSetFactor* warm_factor = nullptr;
  bool keep_factor = false;  // return the final working set's factor (QPResult::factor)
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
  long reused = 0;  // working-set members taken from options.warm_factor (not factored again)
  std::shared_ptr<WorkingSetFactor> factor;  // with options.keep_factor (null if none)
};

// Throws std::invalid_argument on malformed input. An infeasible problem is reported through
// result.feasible = false (z = x then); callers decide whether that is an error.
QPResult solve_projection_qp(const Eigen::VectorXd& x, const Eigen::VectorXd& mass,
                             const SparseRowMatrix& G, const Eigen::VectorXd& h,
                             const QPOptions& options = {});

}  // namespace diffcloth::collision
