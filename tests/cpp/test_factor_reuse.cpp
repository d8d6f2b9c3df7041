// Factor reuse (core/factor_reuse.h): the conjugate gradients preconditioned with a nearby
// matrix's factor solve to the direct solve's result; a far one does not converge within the
// bound and StepFactor falls back to a factorization; the recent factors per scene and pattern.
#include <gtest/gtest.h>

#include <cmath>
#include <memory>
#include <vector>

#include "core/cholmod_solver.h"
#include "core/factor_reuse.h"
#include "core/sparse_system.h"

namespace diffcloth {
namespace {

// A chain of n vertices: diagonal blocks d I (plus a small asymmetric-free coupling), blocks
// -c I between neighbours; symmetric positive definite for d > 2 c.
struct Chain {
  std::shared_ptr<BlockPattern> pattern;
  std::shared_ptr<CholmodSolver> solver;
  explicit Chain(int n) {
    std::vector<std::pair<int64_t, int64_t>> pairs;
    for (int i = 0; i + 1 < n; ++i) pairs.emplace_back(i, i + 1);
    pattern = std::make_shared<BlockPattern>(n, pairs);
    solver = std::make_shared<CholmodSolver>(3 * n, pattern->col_ptr(), pattern->row_index());
  }
  std::vector<double> blocks(double d, double c) const {
    std::vector<double> b(9 * pattern->num_blocks(), 0.0);
    for (int64_t k = 0; k < pattern->num_blocks(); ++k) {
      const bool diag = pattern->block_row(k) == pattern->block_col(k);
      const double s = diag ? d + 0.01 * pattern->block_row(k) : -c;
      for (int a = 0; a < 3; ++a) b[9 * k + 4 * a] = s;
      if (diag) b[9 * k + 1] = b[9 * k + 3] = 0.1;  // a symmetric off-diagonal entry
    }
    return b;
  }
  std::shared_ptr<CholeskyFactor> factor(const std::vector<double>& blocks) const {
    std::vector<double> values(pattern->entry_source().size());
    pattern->to_csc(blocks.data(), values.data());
    return solver->factorize(values.data());
  }
};

double relative_difference(const std::vector<double>& a, const std::vector<double>& b) {
  double d = 0.0, m = 0.0;
  for (size_t k = 0; k < a.size(); ++k)
    d = std::max(d, std::abs(a[k] - b[k])), m = std::max(m, std::abs(b[k]));
  return d / m;
}

TEST(FactorReuse, NearbyFactorSolvesToTheDirectResult) {
  const Chain chain(40);
  const auto near = chain.blocks(4.0, 1.0), now = chain.blocks(4.2, 1.05);
  std::vector<double> b(120), x(120), exact(120);
  for (int k = 0; k < 120; ++k) b[k] = std::sin(0.3 * k);
  chain.factor(now)->solve(b.data(), exact.data());
  const auto P = chain.factor(near);
  const int it = reuse_cg(*chain.pattern, now.data(), *P, b.data(), x.data(), kReuseTolerance,
                          kReuseMaxIterations);
  EXPECT_GT(it, 1);
  EXPECT_LE(it, kReuseRefactorAfter);
  EXPECT_LT(relative_difference(x, exact), 1e-12);
  // StepFactor the same way, counted
  const StepFactor step(P, chain.solver, chain.pattern, now);
  EXPECT_FALSE(step.exact());
  SolveCounts counts;
  step.solve(b.data(), x.data(), &counts);
  EXPECT_EQ(counts.pcg_solves, 1);
  EXPECT_EQ(counts.fallbacks, 0);
  EXPECT_EQ(counts.cg_iterations, it);
  EXPECT_LT(relative_difference(x, exact), 1e-12);
}

TEST(FactorReuse, FarFactorFallsBackToAFactorization) {
  const Chain chain(200);
  const auto far = chain.blocks(2.01, 1.0), now = chain.blocks(200.0, 1.0);
  std::vector<double> b(600), x(600), exact(600);
  for (int k = 0; k < 600; ++k) b[k] = std::cos(0.7 * k);
  chain.factor(now)->solve(b.data(), exact.data());
  const auto P = chain.factor(far);
  EXPECT_EQ(reuse_cg(*chain.pattern, now.data(), *P, b.data(), x.data(), kReuseTolerance,
                     kReuseMaxIterations),
            -1);
  const StepFactor step(P, chain.solver, chain.pattern, now);
  SolveCounts counts;
  step.solve(b.data(), x.data(), &counts);
  EXPECT_EQ(counts.fallbacks, 1);
  EXPECT_EQ(counts.factorizations, 1);
  EXPECT_LT(relative_difference(x, exact), 1e-13);
}

TEST(FactorReuse, RecentFactorsPerSceneAndPattern) {
  const Chain chain(5);
  const auto L = chain.factor(chain.blocks(4.0, 1.0));
  RecentFactors recent;
  EXPECT_EQ(recent.take(0, 7), nullptr);
  recent.keep(0, {L, 7, false});
  EXPECT_EQ(recent.take(0, 7), L);
  EXPECT_EQ(recent.take(0, 8), nullptr);  // another pattern
  EXPECT_EQ(recent.take(1, 7), nullptr);  // another scene
  recent.keep(0, {L, 7, true});
  EXPECT_EQ(recent.take(0, 7), nullptr);  // stale
  recent.keep(0, {L, 7, false});
  recent.clear();
  EXPECT_EQ(recent.take(0, 7), nullptr);
}

}  // namespace
}  // namespace diffcloth
