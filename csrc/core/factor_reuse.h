// Factor reuse (ModelOptions(linear_solver="reuse"), ModelFlag LINEAR_SOLVER_REUSE): the step's
// system A x = b solved by conjugate gradients preconditioned with the factor of a recent step's
// matrix, kept per scene, instead of a factorization of A each step. The conjugate gradients
// stop when the preconditioned residual, the estimate of the error, is below kReuseTolerance of
// the solution (the result equals the direct solve's to about that, relative); past
// kReuseMaxIterations the step factors its own A and solves with it (a fallback, counted). A
// solve that took more than kReuseRefactorAfter iterations marks the factor stale: the next step
// refactors. A step whose pattern differs from the factor's (new proximity pairs, another size)
// refactors. The backward solves its adjoint system the same way, with the preconditioner the
// forward used, to the same tolerance.
#pragma once

#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <vector>

#include "core/cholmod_solver.h"
#include "core/sparse_system.h"

namespace diffcloth {

constexpr double kReuseTolerance = 1e-13;
constexpr int kReuseMaxIterations = 20;
constexpr int kReuseRefactorAfter = 8;

// What the step's linear solves did (summed over a forward or a backward).
struct SolveCounts {
  int64_t factorizations = 0;  // numeric factorizations
  int64_t pcg_solves = 0;      // solves by the preconditioned conjugate gradients
  int64_t cg_iterations = 0;   // their iterations, in all
  int64_t fallbacks = 0;       // of them, those that did not converge and refactored
  // extended patterns (proximity pairs outside the mesh's own) built and analysed, not kept
  int64_t pattern_builds = 0;
  SolveCounts& operator+=(const SolveCounts& o) {
    factorizations += o.factorizations, pcg_solves += o.pcg_solves;
    cg_iterations += o.cg_iterations, fallbacks += o.fallbacks;
    pattern_builds += o.pattern_builds;
    return *this;
  }
};

// Conjugate gradients on the symmetric matrix `blocks` (block storage of `pattern`),
// preconditioned with `factor`, from x = 0, until |P^-1 r| <= tol |x|. Returns the iterations,
// or -1 when it did not get there within max_iterations (or the matrix is not positive
// definite along a direction).
int reuse_cg(const BlockPattern& pattern, const double* blocks, const CholeskyFactor& factor,
             const double* b, double* x, double tol, int max_iterations);

// The solve of one step's matrix A, kept for the backward: A's own factor, or a recent one with A
// itself (pattern and block storage), solved by reuse_cg.
class StepFactor {
 public:
  explicit StepFactor(std::shared_ptr<CholeskyFactor> own);
  StepFactor(std::shared_ptr<CholeskyFactor> preconditioner, std::shared_ptr<CholmodSolver> solver,
             std::shared_ptr<const BlockPattern> pattern, std::vector<double> blocks);
  // x = A^-1 b; a preconditioned solve that does not converge factors A and solves with it.
  void solve(const double* b, double* x, SolveCounts* counts = nullptr) const;
  bool exact() const { return blocks_.empty(); }
  int64_t bytes() const;

 private:
  std::shared_ptr<CholeskyFactor> factor_;
  std::shared_ptr<CholmodSolver> solver_;  // A's pattern's, for the fallback
  std::shared_ptr<const BlockPattern> pattern_;
  std::vector<double> blocks_;
};

// The recent factor of one scene: the factor, the id of its pattern (SystemPattern::id) and
// whether the next step should refactor.
struct RecentFactor {
  std::shared_ptr<CholeskyFactor> factor;
  uint64_t pattern_id = 0;
  bool stale = false;
};

// The recent factors of a topology's scenes (the single step's is scene 0, a batch's scene b
// is b), shared by the topology and its replicas; safe to use from several threads.
class RecentFactors {
 public:
  // The scene's factor if it is of this pattern and not stale, else null.
  std::shared_ptr<CholeskyFactor> take(int64_t scene, uint64_t pattern_id);
  void keep(int64_t scene, RecentFactor f);
  void clear();

 private:
  std::mutex mutex_;
  std::map<int64_t, RecentFactor> slots_;
};

}  // namespace diffcloth
