// The sparse Cholesky of core/cholmod_solver.h: factor and solve, a matrix that is not
// positive definite, factors that outlive the solver's last other owner, replicas that factor
// at once on several threads with the same results, released factors factored into again with
// the same bits as fresh ones, the same factor as cholmod_factorize's, CHOLMOD's OpenMP
// regions run inline or through libgomp with the same bits.
#include <cholmod.h>
#include <gtest/gtest.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#include <cmath>
#include <cstring>
#include <memory>
#include <stdexcept>
#include <thread>
#include <vector>

#include "core/cholmod_openmp.h"
#include "core/cholmod_solver.h"

namespace diffcloth {
namespace {

// The n x n tridiagonal matrix (diag, -1), upper triangle by columns.
struct Tridiagonal {
  int n;
  double diag;
  std::vector<int> col_ptr, row_index;
  std::vector<double> values;
  Tridiagonal(int n_, double diag_) : n(n_), diag(diag_) {
    col_ptr.push_back(0);
    for (int j = 0; j < n; ++j) {
      if (j > 0) row_index.push_back(j - 1), values.push_back(-1.0);
      row_index.push_back(j), values.push_back(diag);
      col_ptr.push_back(int(row_index.size()));
    }
  }
  std::vector<double> times(const std::vector<double>& x) const {
    std::vector<double> y(n);
    for (int i = 0; i < n; ++i)
      y[i] = diag * x[i] - (i > 0 ? x[i - 1] : 0) - (i + 1 < n ? x[i + 1] : 0);
    return y;
  }
};

// A grid of m x m nodes with 3 unknowns each (as the cloth's systems), every node coupled to
// its 8 neighbours by a full 3x3 block: diagonal blocks d I + 0.3 (1 - I), the others
// -I - 0.1 (1 - I); positive definite for d > 10.2 (Gershgorin). Upper triangle by columns.
// Its 27 entries per column take CHOLMOD's supernodal factorization at m = 20, the simplicial
// one at m = 3.
struct BlockGrid {
  int n;
  std::vector<int> col_ptr, row_index;
  std::vector<double> values;
  BlockGrid(int m, double d) : n(3 * m * m) {
    col_ptr.push_back(0);
    for (int j = 0; j < n; ++j) {
      const int node = j / 3, jx = node % m, jy = node / m;
      for (int dy = -1; dy <= 1; ++dy)
        for (int dx = -1; dx <= 1; ++dx) {
          const int ix = jx + dx, iy = jy + dy;
          if (ix < 0 || ix >= m || iy < 0 || iy >= m) continue;
          const int other = iy * m + ix;
          for (int q = 0; q < 3; ++q) {
            const int i = 3 * other + q;
            if (i > j) continue;
            const bool same = i % 3 == j % 3;
            row_index.push_back(i);
            values.push_back(other == node ? (same ? d : 0.3) : (same ? -1.0 : -0.1));
          }
        }
      col_ptr.push_back(int(row_index.size()));
    }
  }
};

std::vector<double> solve_with(const std::shared_ptr<CholeskyFactor>& L, int n) {
  std::vector<double> b(n), x(n);
  for (int i = 0; i < n; ++i) b[i] = std::sin(0.37 * i) + 0.5;
  L->solve(b.data(), x.data());
  return x;
}

TEST(CholmodSolver, ReleasedFactorsAreFactoredIntoAgainWithTheSameBits) {
  for (const int m : {3, 20}) {  // simplicial and supernodal
    const BlockGrid A(m, 11.0), B(m, 15.0);
    auto solver = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index);
    auto fresh = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index);
    auto first = solver->factorize(A.values.data());
    EXPECT_EQ(first->supernodal(), m == 20);
    EXPECT_EQ(solver->spare_factors(), 0);
    first.reset();
    EXPECT_EQ(solver->spare_factors(), 1);
    const auto again = solver->factorize(B.values.data());  // into the released factor
    EXPECT_EQ(solver->spare_factors(), 0);
    EXPECT_EQ(solve_with(again, A.n), solve_with(fresh->factorize(B.values.data()), A.n));
    EXPECT_EQ(solve_with(solver->factorize(A.values.data()), A.n),
              solve_with(fresh->factorize(A.values.data()), A.n));
  }
}

TEST(CholmodSolver, AReleasedFactorThatAFailedFactorizationTookIsFreed) {
  const Tridiagonal bad(10, 1.0), good(10, 3.0);  // as in MatrixThatIsNotPositiveDefiniteThrows
  auto solver = std::make_shared<CholmodSolver>(bad.n, bad.col_ptr, bad.row_index, true);
  solver->factorize(good.values.data()).reset();
  EXPECT_EQ(solver->spare_factors(), 1);
  EXPECT_THROW(solver->factorize(bad.values.data()), std::runtime_error);
  EXPECT_EQ(solver->spare_factors(), 0);
  auto fresh = std::make_shared<CholmodSolver>(bad.n, bad.col_ptr, bad.row_index, true);
  EXPECT_EQ(solve_with(solver->factorize(good.values.data()), good.n),
            solve_with(fresh->factorize(good.values.data()), good.n));
}

TEST(CholmodSolver, FactorsAndSolvesSeveralRightHandSides) {
  const Tridiagonal A(50, 2.5);
  auto solver = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index);
  EXPECT_EQ(solver->n(), 50);
  EXPECT_EQ(solver->nnz(), 99);
  const std::shared_ptr<CholeskyFactor> L = solver->factorize(A.values.data());
  EXPECT_GT(L->bytes(), 0);
  std::vector<double> b(100), x(100);
  for (int i = 0; i < 100; ++i) b[i] = 1.0 + 0.1 * i;
  L->solve(b.data(), x.data(), 2);
  for (int r = 0; r < 2; ++r) {
    const std::vector<double> xr(x.begin() + 50 * r, x.begin() + 50 * (r + 1));
    const std::vector<double> y = A.times(xr);
    for (int i = 0; i < 50; ++i) EXPECT_NEAR(y[i], b[50 * r + i], 1e-12);
  }
}

TEST(CholmodSolver, MatrixThatIsNotPositiveDefiniteThrows) {
  const Tridiagonal A(10, 1.0);  // eigenvalues 1 - 2 cos(k pi / 11) < 0 for small k
  auto solver = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index, true);
  EXPECT_THROW(solver->factorize(A.values.data()), std::runtime_error);
  const Tridiagonal B(10, 3.0);  // the same pattern, positive definite: the solver still works
  EXPECT_NO_THROW(solver->factorize(B.values.data()));
}

TEST(CholmodSolver, FactorKeepsItsSolverAlive) {
  const Tridiagonal A(8, 4.0);
  std::shared_ptr<CholeskyFactor> L;
  {
    auto solver = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index);
    L = solver->factorize(A.values.data());
  }
  std::vector<double> b(8, 1.0), x(8);
  L->solve(b.data(), x.data());
  const std::vector<double> y = A.times(x);
  for (int i = 0; i < 8; ++i) EXPECT_NEAR(y[i], 1.0, 1e-12);
}

TEST(CholmodSolver, ReplicaFactorsAtOnceBitForBit) {
  const Tridiagonal A(200, 2.5);
  auto solver = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index);
  auto replica = solver->replica();
  EXPECT_EQ(replica->n(), 200);
  EXPECT_EQ(replica->nnz(), solver->nnz());
  std::vector<double> b(200), x_solver(200), x_replica(200);
  for (int i = 0; i < 200; ++i) b[i] = 1.0 + 0.01 * i;
  // both factor and solve at once, each on its own workspace
  std::thread other(
      [&] { replica->factorize(A.values.data())->solve(b.data(), x_replica.data()); });
  solver->factorize(A.values.data())->solve(b.data(), x_solver.data());
  other.join();
  for (int i = 0; i < 200; ++i) EXPECT_EQ(x_solver[i], x_replica[i]) << i;
}

// The solution of A x = b by cholmod_analyze, cholmod_factorize and cholmod_solve on A as
// given (the upper triangle), with the solver's settings: what CholmodSolver::factorize
// replaces with its pre-permuted matrix.
std::vector<double> cholmod_factorize_solve(const BlockGrid& A, bool quick) {
  cholmod_common c;
  cholmod_start(&c);
  c.supernodal = CHOLMOD_AUTO;
  c.final_ll = 0;
  c.nmethods = quick ? 1 : 3;
  c.method[0].ordering = CHOLMOD_AMD;
  c.method[1].ordering = CHOLMOD_METIS;
  c.method[2].ordering = CHOLMOD_NESDIS;
  std::vector<int> p = A.col_ptr, i = A.row_index;
  std::vector<double> x = A.values;
  cholmod_sparse M;
  std::memset(&M, 0, sizeof(M));
  M.nrow = M.ncol = A.n;
  M.nzmax = i.size();
  M.p = p.data(), M.i = i.data(), M.x = x.data();
  M.stype = 1, M.itype = CHOLMOD_INT, M.xtype = CHOLMOD_REAL, M.dtype = CHOLMOD_DOUBLE;
  M.sorted = 1, M.packed = 1;
  cholmod_factor* L = cholmod_analyze(&M, &c);
  cholmod_factorize(&M, L, &c);
  cholmod_dense* B = cholmod_zeros(A.n, 1, CHOLMOD_REAL, &c);
  for (int k = 0; k < A.n; ++k) static_cast<double*>(B->x)[k] = std::sin(0.37 * k) + 0.5;
  cholmod_dense* X = cholmod_solve(CHOLMOD_A, L, B, &c);
  std::vector<double> out(static_cast<double*>(X->x), static_cast<double*>(X->x) + A.n);
  cholmod_free_dense(&X, &c);
  cholmod_free_dense(&B, &c);
  cholmod_free_factor(&L, &c);
  cholmod_finish(&c);
  return out;
}

TEST(CholmodSolver, FactorsAsCholmodFactorizeBitForBit) {
  for (const bool quick : {true, false})
    for (const int m : {3, 20}) {  // simplicial and supernodal
      const BlockGrid A(m, 11.0);
      auto solver = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index, quick);
      EXPECT_EQ(solve_with(solver->factorize(A.values.data()), A.n),
                cholmod_factorize_solve(A, quick))
          << "m = " << m << ", quick = " << quick;
    }
}

TEST(CholmodOpenMP, InlineRegionsGiveTheSameBits) {
#if defined(__linux__) && defined(__x86_64__) && defined(_OPENMP)
  EXPECT_EQ(cholmod_openmp::regions(), "inline");
#endif
  const BlockGrid A(20, 11.0);  // supernodal: CHOLMOD opens its regions
  auto solver = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index);
  const std::vector<double> inline_x = solve_with(solver->factorize(A.values.data()), A.n);
  EXPECT_FALSE(cholmod_openmp::set_inline(false));
  EXPECT_EQ(cholmod_openmp::regions(), "inactive");
  const std::vector<double> libgomp_x = solve_with(solver->factorize(A.values.data()), A.n);
  cholmod_openmp::set_inline(true);
  EXPECT_EQ(inline_x, libgomp_x);
}

TEST(CholmodOpenMP, FactorsInsideACallersOpenMPTeam) {
  // Inside a team of two, a region's body must not run inline: it would see the team's two
  // threads and take half of each loop. Each thread factors on its own replica.
  const BlockGrid A(20, 11.0);
  auto solver = std::make_shared<CholmodSolver>(A.n, A.col_ptr, A.row_index);
  const std::vector<double> alone = solve_with(solver->factorize(A.values.data()), A.n);
  std::vector<std::shared_ptr<CholmodSolver>> replicas = {solver->replica(), solver->replica()};
  std::vector<std::vector<double>> in_team(2);
#ifdef _OPENMP
#pragma omp parallel num_threads(2)
  {
    const int t = omp_get_thread_num();
    try {
      if (t < 2) in_team[t] = solve_with(replicas[t]->factorize(A.values.data()), A.n);
    } catch (const std::exception& e) {
      ADD_FAILURE() << "thread " << t << ": " << e.what();
    }
  }
#endif
  for (int t = 0; t < 2; ++t) {
    if (in_team[t].empty())  // a team of one (or a failure): the replica factors here
      in_team[t] = solve_with(replicas[t]->factorize(A.values.data()), A.n);
    EXPECT_EQ(in_team[t], alone) << "thread " << t;
  }
}

}  // namespace
}  // namespace diffcloth
