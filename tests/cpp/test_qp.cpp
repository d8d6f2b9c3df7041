// The projection QP (core/collision/qp.h), the impact zones (impact_zones.h) and the two
// backward routes (qr_backward.h): closed forms, KKT conditions, infeasibility, warm starts,
// zones over shared vertices, QR against the dense KKT, rank-deficient active sets.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <thread>
#include <vector>

#include "core/collision/impact_zones.h"
#include "core/collision/qp.h"
#include "core/collision/qr_backward.h"
#include "test_helpers.h"

namespace diffcloth::collision {
namespace {

SparseRowMatrix sparse(const Eigen::MatrixXd& D) { return D.sparseView(); }

struct Problem {
  Eigen::VectorXd x, mass, h;
  Eigen::MatrixXd G;
};

// About half the constraints violated at x.
Problem random_problem(unsigned seed, long n, long m) {
  test::Random rng(seed);
  Problem p;
  p.x = rng.vector(n);
  p.mass.resize(n);
  for (long i = 0; i < n; ++i) p.mass[i] = rng.uniform(0.2, 1.2);
  p.G.resize(m, n);
  for (long i = 0; i < m; ++i) p.G.row(i) = rng.vector(n).transpose();
  p.h = -(p.G * p.x) + rng.vector(m);
  return p;
}

TEST(ProjectionQP, OneViolatedConstraintHasTheClosedForm) {
  const Eigen::VectorXd x = Eigen::Vector3d(0.1, -0.2, 0.3);
  const Eigen::VectorXd mass = Eigen::Vector3d(1.0, 2.0, 3.0);
  Eigen::MatrixXd G(1, 3);
  G << 0.5, -1.0, 2.0;
  const Eigen::VectorXd h = Eigen::VectorXd::Constant(1, -2.0);
  const QPResult r = solve_projection_qp(x, mass, sparse(G), h);
  ASSERT_TRUE(r.feasible && r.converged);
  const Eigen::VectorXd g = G.row(0).transpose();
  const double lam = -(g.dot(x) + h[0]) / g.cwiseQuotient(mass).dot(g);
  EXPECT_NEAR(r.lambda[0], lam, 1e-12);
  EXPECT_LT((r.z - (x + g.cwiseQuotient(mass) * lam)).norm(), 1e-12);
}

TEST(ProjectionQP, FeasiblePointIsUnchanged) {
  Problem p = random_problem(1, 6, 4);
  p.h = -(p.G * p.x) + Eigen::VectorXd::Ones(4);
  const QPResult r = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h);
  EXPECT_TRUE(r.converged);
  EXPECT_EQ((r.z - p.x).norm(), 0.0);
  EXPECT_EQ(r.lambda.norm(), 0.0);
}

TEST(ProjectionQP, ContradictoryConstraintsAreInfeasible) {
  Eigen::MatrixXd G(2, 1);
  G << 1.0, -1.0;  // z >= 1 and -z >= 0
  const QPResult r = solve_projection_qp(Eigen::VectorXd::Zero(1), Eigen::VectorXd::Ones(1),
                                         sparse(G), Eigen::Vector2d(-1.0, 0.0));
  EXPECT_FALSE(r.feasible);
}

TEST(ProjectionQP, RandomProblemsSatisfyTheKKTConditions) {
  for (unsigned seed = 0; seed < 10; ++seed) {
    const Problem p = random_problem(seed, 12, 8);
    const QPResult r = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h);
    ASSERT_TRUE(r.feasible && r.converged) << "seed " << seed;
    const Eigen::VectorXd slack = p.G * r.z + p.h;
    EXPECT_GT(slack.minCoeff(), -1e-10);
    EXPECT_GE(r.lambda.minCoeff(), 0.0);
    EXPECT_LT(r.lambda.cwiseProduct(slack).cwiseAbs().maxCoeff(), 1e-9);
    const Eigen::VectorXd stationarity =
        p.mass.cwiseProduct(r.z - p.x) - p.G.transpose() * r.lambda;
    EXPECT_LT(stationarity.cwiseAbs().maxCoeff(), 1e-8);
  }
}

TEST(ProjectionQP, WarmStartAndDuplicatesGiveTheSameSolution) {
  const Problem p = random_problem(4, 12, 8);
  const QPResult cold = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h);
  QPOptions opt;
  for (long i = 0; i < 8; ++i)
    if (cold.lambda[i] > 0) opt.warm_start.push_back(i);
  ASSERT_FALSE(opt.warm_start.empty());
  const QPResult warm = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h, opt);
  EXPECT_LT((warm.z - cold.z).norm(), 1e-12);
  // Every constraint twice: the same z (the working set stays independent).
  Eigen::MatrixXd G2(16, 12);
  G2 << p.G, p.G;
  Eigen::VectorXd h2(16);
  h2 << p.h, p.h;
  const QPResult dup = solve_projection_qp(p.x, p.mass, sparse(G2), h2);
  ASSERT_TRUE(dup.feasible && dup.converged);
  EXPECT_LT((dup.z - cold.z).norm(), 1e-10);
}

TEST(ProjectionQP, NearlyParallelConstraintsEndWithTheTighterOneActive) {
  // z_3 >= 0.1 and a constraint 1e-9 tighter with its normal tilted by 1e-9: dependent to the
  // solver's tolerance. Started from the looser one, the tighter one takes its place: both
  // hold, and the solution is the cold solve's to the bit.
  const Eigen::VectorXd x = Eigen::Vector3d(0.0, 0.0, 0.0);
  const Eigen::VectorXd mass = Eigen::Vector3d(1.0, 1.0, 1.0);
  Eigen::MatrixXd G(2, 3);
  G << 0.0, 0.0, 1.0, 1e-9, 0.0, 1.0;
  const Eigen::VectorXd h = Eigen::Vector2d(-0.1, -0.1 - 1e-9);
  const QPResult cold = solve_projection_qp(x, mass, sparse(G), h);
  QPOptions opt;
  opt.warm_start = {0};
  const QPResult warm = solve_projection_qp(x, mass, sparse(G), h, opt);
  for (const QPResult* r : {&cold, &warm}) {
    ASSERT_TRUE(r->feasible && r->converged && r->strict);
    EXPECT_GE((G * r->z + h).minCoeff(), -1e-15);
    EXPECT_EQ(r->lambda[0], 0.0);
    EXPECT_GT(r->lambda[1], 0.0);
  }
  EXPECT_TRUE((warm.z.array() == cold.z.array()).all());
  EXPECT_TRUE((warm.lambda.array() == cold.lambda.array()).all());
  EXPECT_GT(warm.changes, 0);  // the swap
}

TEST(ProjectionQP, StrictSolutionsDoNotDependOnTheStart) {
  for (unsigned seed = 0; seed < 10; ++seed) {
    const Problem p = random_problem(seed, 12, 8);
    const QPResult cold = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h);
    ASSERT_TRUE(cold.strict) << "seed " << seed;
    for (long first = 0; first < 8; ++first) {  // any one constraint, then every other one
      QPOptions opt;
      opt.warm_start = {first};
      for (long i = 0; i < 8; i += 2) opt.warm_start.push_back(i);
      const QPResult warm = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h, opt);
      ASSERT_TRUE(warm.strict);
      EXPECT_TRUE((warm.z.array() == cold.z.array()).all()) << "seed " << seed;
      EXPECT_TRUE((warm.lambda.array() == cold.lambda.array()).all()) << "seed " << seed;
    }
  }
}

// A solve of the first m0 constraints keeps its factor; the solve of all m starts from it
// (its active set, updated for the deeper violation in place) and ends on the cold solution.
TEST(ProjectionQP, AFactorKeptFromASmallerProblemStartsTheLargerOne) {
  for (unsigned seed = 0; seed < 10; ++seed) {
    const long n = 30, m0 = 12, m = 20;
    Problem p = random_problem(100 + seed, n, m);
    p.h.tail(m - m0).array() -= 1.0;  // the added constraints violated deeper: the scale grows
    QPOptions first;
    first.keep_factor = true;
    const QPResult small =
        solve_projection_qp(p.x, p.mass, sparse(p.G.topRows(m0)), p.h.head(m0), first);
    ASSERT_TRUE(small.strict && small.factor) << "seed " << seed;
    for (long i = 0; i < m0; ++i)  // the factor holds the active set
      EXPECT_EQ(small.lambda[i] > 0,
                std::count(small.factor->rows.begin(), small.factor->rows.end(), i) == 1);
    const QPResult cold = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h);
    ASSERT_TRUE(cold.strict) << "seed " << seed;
    QPOptions own, guess;
    for (long i = 0; i < m0; ++i)
      if (small.lambda[i] > 0) own.warm_start.push_back(i);
    guess.warm_start = own.warm_start;
    guess.warm_prefix = long(own.warm_start.size());
    for (long i = m0; i < m; ++i) guess.warm_start.push_back(i);
    own.warm_factor = guess.warm_factor = small.factor.get();
    for (const QPOptions* opt : {&own, &guess}) {
      const QPResult warm = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h, *opt);
      ASSERT_TRUE(warm.strict) << "seed " << seed;
      EXPECT_EQ(warm.reused, long(own.warm_start.size())) << "seed " << seed;
      EXPECT_TRUE((warm.z.array() == cold.z.array()).all()) << "seed " << seed;
      EXPECT_TRUE((warm.lambda.array() == cold.lambda.array()).all()) << "seed " << seed;
    }
  }
}

// Members of the factor that are not in the warm start leave it; a factor of other
// constraints than the problem's (a row out of range) is not used.
TEST(ProjectionQP, AFactorIsUsedOnlyForItsWarmStartMembers) {
  const long n = 30, m = 20;
  const Problem p = random_problem(7, n, m);
  QPOptions keep;
  keep.keep_factor = true;
  const QPResult full = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h, keep);
  ASSERT_TRUE(full.strict && full.factor && full.factor->rows.size() >= 2);
  QPOptions part;
  part.warm_start = {full.factor->rows.front()};
  part.warm_factor = full.factor.get();
  const QPResult r = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h, part);
  ASSERT_TRUE(r.strict);
  EXPECT_EQ(r.reused, 1);
  EXPECT_TRUE((r.z.array() == full.z.array()).all());
  WorkingSetFactor wrong = *full.factor;
  wrong.rows.back() = m + 5;
  part.warm_factor = &wrong;
  const QPResult r2 = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h, part);
  EXPECT_EQ(r2.reused, 0);
  EXPECT_TRUE((r2.z.array() == full.z.array()).all());
}

TEST(ImpactZones, ConstraintsSharingVerticesFormOneZone) {
  std::vector<ZoneConstraint> cons(3);
  cons[0].verts = {0, 1, -1, -1};
  cons[1].verts = {1, 2, -1, -1};
  cons[2].verts = {3, -1, -1, -1};
  long zones = 0;
  const std::vector<long> id = impact_zone_ids(cons, 5, zones);
  EXPECT_EQ(zones, 2);
  EXPECT_EQ(id, (std::vector<long>{0, 0, 1}));
}

TEST(ImpactZones, VertexBelowAFloorIsLiftedToTheThickness) {
  Positions x = Positions::Zero(3, 3);
  x(0, 2) = -0.05;
  x(2, 2) = 0.2;
  ZoneConstraint c;
  c.verts = {0, -1, -1, -1};  // the floor's vertices are fixed: their terms are in h
  c.normal = Vec3(0, 0, 1);
  c.weights = {1.0, 0.0, 0.0, 0.0};
  c.h = -0.01;
  const Eigen::VectorXd mass = Eigen::Vector3d(2.0, 1.0, 1.0);
  const ZoneSolution sol = solve_impact_zones(x, mass, {c});
  ASSERT_EQ(sol.zones, 1);
  EXPECT_FALSE(sol.failed[0]);
  EXPECT_NEAR(sol.z(0, 2), 0.01, 1e-14);
  EXPECT_NEAR(sol.lambda[0], 2.0 * 0.06, 1e-12);
  EXPECT_EQ((sol.z.bottomRows(2) - x.bottomRows(2)).norm(), 0.0);  // outside every zone
}

// One zone of 5 impacts among 6 vertices, each touching 2 to 4 of them, all violated at x.
std::vector<ZoneConstraint> random_zone(test::Random& rng, const Positions& x) {
  const std::vector<std::array<long, 4>> verts = {
      {0, 1, 2, -1}, {1, 2, 3, -1}, {2, 3, 4, 5}, {3, 4, -1, -1}, {4, 5, 0, -1}};
  std::vector<ZoneConstraint> cons(verts.size());
  for (size_t i = 0; i < cons.size(); ++i) {
    ZoneConstraint& c = cons[i];
    c.normal = rng.vec3().normalized();
    c.weights = {1.0, -0.3, -0.3, -0.4};
    c.verts = verts[i];
    double s = 0;
    for (int k = 0; k < 4; ++k)
      if (c.verts[k] >= 0) s += c.weights[k] * c.normal.dot(Vec3(x.row(c.verts[k])));
    c.h = -s - rng.uniform(0.05, 0.2);
  }
  return cons;
}

// Runs the chunks of a ParallelFor on their own threads, up to `threads` at a time.
ParallelFor thread_loop(int threads) {
  return [threads](int64_t n, int64_t grain, const std::function<void(int64_t, int64_t)>& fn) {
    const int64_t chunk = std::max(grain, (n + threads - 1) / threads);
    std::vector<std::thread> pool;
    for (int64_t b = 0; b < n; b += chunk)
      pool.emplace_back([&fn, b, n, chunk] { fn(b, std::min(n, b + chunk)); });
    for (std::thread& t : pool) t.join();
  };
}

TEST(ImpactZones, ZonesOnThreadsAndFromHintsMatchTheSerialSolve) {
  // 60 zones of 5 impacts among 6 vertices each.
  test::Random rng(11);
  const long zones = 60;
  Positions x(6 * zones, 3);
  for (long v = 0; v < x.rows(); ++v) x.row(v) = rng.vec3().transpose();
  Eigen::VectorXd mass(x.rows());
  for (long v = 0; v < x.rows(); ++v) mass[v] = rng.uniform(0.5, 1.5);
  std::vector<ZoneConstraint> cons;
  for (long z = 0; z < zones; ++z) {
    const Positions local = x.middleRows(6 * z, 6);
    for (ZoneConstraint c : random_zone(rng, local)) {
      for (long& v : c.verts)
        if (v >= 0) v += 6 * z;
      cons.push_back(c);
    }
  }
  const ZoneSolution serial = solve_impact_zones(x, mass, cons);
  ASSERT_EQ(serial.zones, zones);
  std::vector<char> hint(cons.size(), 0);
  for (size_t i = 0; i < cons.size(); i += 3) hint[i] = 1;
  for (const ZoneSolution& sol :
       {solve_impact_zones(x, mass, cons, nullptr, {}, {}, thread_loop(2)),
        solve_impact_zones(x, mass, cons, nullptr, {}, {}, thread_loop(3)),
        solve_impact_zones(x, mass, cons, nullptr, hint, {}, thread_loop(2))}) {
    EXPECT_TRUE((sol.z.array() == serial.z.array()).all());
    EXPECT_TRUE((sol.lambda.array() == serial.lambda.array()).all());
    EXPECT_EQ(sol.failed, serial.failed);
  }
  EXPECT_EQ(serial.work.qps, zones);
}

// Two zones solved in one round merge in the next through new impacts: the merged zone's QP
// starts from the larger previous zone's factor, and ends where a solve of the merged
// constraints without a previous round ends.
TEST(ImpactZones, AMergedZoneStartsFromThePreviousFactor) {
  for (unsigned seed = 0; seed < 5; ++seed) {
    test::Random rng(40 + seed);
    Positions x(12, 3);
    for (long v = 0; v < x.rows(); ++v) x.row(v) = rng.vec3().transpose();
    Eigen::VectorXd mass(x.rows());
    for (long v = 0; v < x.rows(); ++v) mass[v] = rng.uniform(0.5, 1.5);
    std::vector<ZoneConstraint> cons = random_zone(rng, x.topRows(6));
    for (ZoneConstraint c : random_zone(rng, x.bottomRows(6))) {
      for (long& v : c.verts)
        if (v >= 0) v += 6;
      cons.push_back(c);
    }
    const ZoneSolution round0 = solve_impact_zones(x, mass, cons);
    ASSERT_EQ(round0.zones, 2);
    ASSERT_TRUE(round0.factors[0] && round0.factors[1]);
    // New impacts, deeper than any before, joining the two zones.
    std::vector<ZoneConstraint> all = cons;
    for (int k = 0; k < 2; ++k) {
      ZoneConstraint c;
      c.verts = {long(k), 6 + long(k), -1, -1};
      c.normal = rng.vec3().normalized();
      c.weights = {1.0, -1.0, 0.0, 0.0};
      c.h = -c.normal.dot(Vec3(x.row(k) - x.row(6 + k))) - 0.5;
      all.push_back(c);
    }
    const ZoneSolution merged = solve_impact_zones(x, mass, all, &round0);
    const ZoneSolution fresh = solve_impact_zones(x, mass, all);
    ASSERT_EQ(merged.zones, 1);
    ASSERT_FALSE(merged.failed[0]);
    EXPECT_GT(merged.work.reused, 0) << "seed " << seed;
    EXPECT_LE(merged.work.reused, long(cons.size()));
    if (merged.strict[0] && fresh.strict[0]) {
      EXPECT_TRUE((merged.z.array() == fresh.z.array()).all()) << "seed " << seed;
      EXPECT_TRUE((merged.lambda.array() == fresh.lambda.array()).all()) << "seed " << seed;
    } else {
      EXPECT_LT((merged.z - fresh.z).norm(), 1e-10) << "seed " << seed;
    }
  }
}

TEST(ImpactZones, QRBackwardMatchesTheDenseKKT) {
  test::Random rng(5);
  Positions x(6, 3);
  for (long v = 0; v < 6; ++v) x.row(v) = rng.vec3().transpose();
  Eigen::VectorXd mass(6);
  for (long v = 0; v < 6; ++v) mass[v] = rng.uniform(0.5, 1.5);
  const auto cons = random_zone(rng, x);
  const ZoneSolution sol = solve_impact_zones(x, mass, cons);
  ASSERT_EQ(sol.zones, 1);
  ASSERT_FALSE(sol.failed[0]);
  ASSERT_GT(sol.lambda.maxCoeff(), 0.0);
  Positions g(6, 3);
  for (long v = 0; v < 6; ++v) g.row(v) = rng.vec3().transpose();
  const ZoneGradients qr = impact_zones_backward(mass, cons, sol.z, sol.lambda, g, true);
  const ZoneGradients kkt = impact_zones_backward(mass, cons, sol.z, sol.lambda, g, false);
  EXPECT_LT((qr.grad_x - kkt.grad_x).norm(), 1e-9);
  EXPECT_LT((qr.grad_normal - kkt.grad_normal).norm(), 1e-9);
  EXPECT_LT((qr.grad_weights - kkt.grad_weights).norm(), 1e-9);
  EXPECT_LT((qr.grad_h - kkt.grad_h).norm(), 1e-9);
  EXPECT_GT(qr.grad_h.norm(), 0.0);
}

TEST(QRBackward, MatchesTheDenseKKTOnRandomProblems) {
  for (unsigned seed = 0; seed < 6; ++seed) {
    const Problem p = random_problem(seed, 10, 6);
    const QPResult r = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h);
    const Eigen::VectorXd g = test::Random(seed + 100).vector(10);
    const ProjectionAdjoint qr = qr_backward(p.mass, sparse(p.G), r.lambda, g);
    const ProjectionAdjoint kkt = kkt_backward(p.mass, sparse(p.G), p.h, r.z, r.lambda, g);
    EXPECT_LT((qr.d_z - kkt.d_z).norm(), 1e-9) << "seed " << seed;
    EXPECT_LT((qr.mu - kkt.mu).norm(), 1e-9) << "seed " << seed;
    EXPECT_EQ(qr.rank, qr.active);  // independent active constraints
    // The adjoint conditions: W d_z + G^T mu = g and G_A d_z = 0.
    EXPECT_LT((p.mass.cwiseProduct(qr.d_z) + p.G.transpose() * qr.mu - g).norm(), 1e-9);
    for (long i = 0; i < 6; ++i)
      if (r.lambda[i] > 0) {
        EXPECT_NEAR(p.G.row(i).dot(qr.d_z), 0.0, 1e-10);
      }
  }
}

TEST(QRBackward, DuplicatedActiveConstraintIsDroppedAndItsMultiplierMoved) {
  const Problem p = random_problem(7, 10, 6);
  const QPResult r = solve_projection_qp(p.x, p.mass, sparse(p.G), p.h);
  long i = 0;
  r.lambda.maxCoeff(&i);
  Eigen::MatrixXd G2(7, 10);
  G2 << p.G, p.G.row(i);
  Eigen::VectorXd lam2(7);
  lam2 << r.lambda, 0.25 * r.lambda[i];
  lam2[i] *= 0.75;
  const Eigen::VectorXd g = test::Random(8).vector(10);
  const ProjectionAdjoint single = qr_backward(p.mass, sparse(p.G), r.lambda, g);
  const ProjectionAdjoint split = qr_backward(p.mass, sparse(G2), lam2, g);
  EXPECT_EQ(split.active, single.active + 1);
  EXPECT_EQ(split.rank, single.rank);
  EXPECT_LT((split.d_z - single.d_z).norm(), 1e-10);
  EXPECT_NEAR(split.mu[i] + split.mu[6], single.mu[i], 1e-10);
  EXPECT_NEAR(split.lambda_eff[i] + split.lambda_eff[6], r.lambda[i], 1e-10);
}

}  // namespace
}  // namespace diffcloth::collision
