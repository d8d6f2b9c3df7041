// Continuous collision detection (core/collision/ccd.h): the coplanarity cubic and its roots,
// vertex-face and edge-edge times of impact, thickness and ArcSim rules, the derivative of the
// time of impact, closest-point queries.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>

#include "core/collision/ccd.h"
#include "test_helpers.h"

namespace diffcloth::collision {
namespace {

using test::at_time;
using test::coplanarity;
using test::Pair;

double cubic_at(const std::array<double, 4>& k, double t) {
  return ((k[0] * t + k[1]) * t + k[2]) * t + k[3];
}

// A vertex falling through the unit right triangle in z = 0 at (px, py), from z = 0.1 to -0.1.
void falling_vertex(double px, double py, Pair& xs, Pair& xe) {
  xs = {Vec3(px, py, 0.1), Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(0, 1, 0)};
  xe = xs;
  xe[0].z() = -0.1;
}

TEST(Coplanarity, CubicMatchesTheDeterminant) {
  test::Random rng(1);
  for (int trial = 0; trial < 20; ++trial) {
    Pair xs, xe;
    for (int k = 0; k < 4; ++k) xs[k] = rng.vec3(), xe[k] = rng.vec3();
    const auto cubic = coplanarity_cubic(xs, xe);
    for (double t : {0.0, 0.3, 0.7, 1.0})
      EXPECT_NEAR(cubic_at(cubic, t), coplanarity(at_time(xs, xe, t)), 1e-12) << "t = " << t;
  }
}

TEST(Coplanarity, RootsAreSortedZerosAndMissNoSignChange) {
  test::Random rng(2);
  for (int trial = 0; trial < 200; ++trial) {
    Pair xs, xe;
    for (int k = 0; k < 4; ++k) xs[k] = rng.vec3(), xe[k] = xs[k] + 2 * rng.vec3();
    bool flat = true;
    const std::vector<double> roots = coplanarity_times(xs, xe, flat);
    ASSERT_FALSE(flat);
    for (size_t i = 0; i < roots.size(); ++i) {
      EXPECT_GE(roots[i], 0.0);
      EXPECT_LE(roots[i], 1.0);
      if (i > 0) {
        EXPECT_LT(roots[i - 1], roots[i]);
      }
      EXPECT_NEAR(coplanarity(at_time(xs, xe, roots[i])), 0.0, 1e-10);
    }
    // Every sign change of the cubic over [0, 1] has a root inside.
    double prev = coplanarity(xs);
    for (int s = 1; s <= 1000; ++s) {
      const double t = s / 1000.0, f = coplanarity(at_time(xs, xe, t));
      if ((f > 0) != (prev > 0) && f != 0 && prev != 0) {
        bool found = false;
        for (double r : roots) found = found || (r >= (s - 1) / 1000.0 - 1e-12 && r <= t + 1e-12);
        EXPECT_TRUE(found) << "trial " << trial << ": no root in [" << t - 1e-3 << ", " << t << "]";
      }
      prev = f;
    }
  }
}

TEST(Coplanarity, MotionInOnePlaneIsIdenticallyZero) {
  const Pair xs = {Vec3(0.2, 0.2, 0), Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(0, 1, 0)};
  Pair xe = xs;
  xe[0] += Vec3(0.3, -0.1, 0);
  xe[2] += Vec3(0.0, 0.2, 0);
  bool flat = false;
  EXPECT_TRUE(coplanarity_times(xs, xe, flat).empty());
  EXPECT_TRUE(flat);
}

TEST(VertexFace, FallingVertexHitsAtTheCrossingTime) {
  Pair xs, xe;
  falling_vertex(0.2, 0.2, xs, xe);
  const CCDResult r = continuous_collision(PairKind::VertexFace, xs, xe, 1e-3);
  ASSERT_TRUE(r.hit);
  EXPECT_NEAR(r.t, 0.5, 1e-12);
  EXPECT_NEAR((r.normal - Vec3(0, 0, 1)).norm(), 0.0, 1e-12);  // the start side is positive
  const std::array<double, 4> w = {1.0, -0.6, -0.2, -0.2};
  for (int k = 0; k < 4; ++k) EXPECT_NEAR(r.weights[k], w[k], 1e-12);
  EXPECT_NEAR(r.bary[0], 0.2, 1e-12);
  EXPECT_NEAR(r.bary[1], 0.2, 1e-12);
  EXPECT_EQ(r.flags, kGenericNormal | kInteriorContact);
}

TEST(VertexFace, VertexPassingBesideTheTriangleMisses) {
  Pair xs, xe;
  falling_vertex(2.0, 0.5, xs, xe);
  EXPECT_FALSE(continuous_collision(PairKind::VertexFace, xs, xe, 1e-3).hit);
  // Moving parallel to the face, above it: no coplanarity time.
  falling_vertex(0.2, 0.2, xs, xe);
  xe[0] = xs[0] + Vec3(0.1, 0, 0);
  EXPECT_FALSE(continuous_collision(PairKind::VertexFace, xs, xe, 1e-3).hit);
}

TEST(VertexFace, ThicknessMakesANearMissAnImpactButNotUnderArcSimRules) {
  Pair xs, xe;
  falling_vertex(-3e-4, 0.5, xs, xe);  // 0.3 mm outside the edge x = 0
  const CCDResult thick = continuous_collision(PairKind::VertexFace, xs, xe, 5e-4);
  ASSERT_TRUE(thick.hit);
  EXPECT_NEAR(thick.t, 0.5, 1e-12);
  EXPECT_EQ(thick.flags & kInteriorContact, 0);  // clamped to the edge
  EXPECT_FALSE(continuous_collision(PairKind::VertexFace, xs, xe, 0.0).hit);
  EXPECT_FALSE(continuous_collision_arcsim(PairKind::VertexFace, xs, xe).hit);
  falling_vertex(0.2, 0.5, xs, xe);
  const CCDResult arcsim = continuous_collision_arcsim(PairKind::VertexFace, xs, xe);
  ASSERT_TRUE(arcsim.hit);
  EXPECT_NEAR(arcsim.t, 0.5, 1e-12);
  EXPECT_LT(arcsim.normal.dot(Vec3(0, 0, -0.2)), 0);  // opposes the relative motion
}

TEST(EdgeEdge, CrossingEdgesHitAtTheirMidpoints) {
  const Pair xs = {Vec3(-0.5, 0, 0.1), Vec3(0.5, 0, 0.1), Vec3(0, -0.5, 0), Vec3(0, 0.5, 0)};
  Pair xe = xs;
  xe[0].z() = xe[1].z() = -0.1;
  const CCDResult r = continuous_collision(PairKind::EdgeEdge, xs, xe, 1e-3);
  ASSERT_TRUE(r.hit);
  EXPECT_NEAR(r.t, 0.5, 1e-12);
  const std::array<double, 4> w = {0.5, 0.5, -0.5, -0.5};
  for (int k = 0; k < 4; ++k) EXPECT_NEAR(r.weights[k], w[k], 1e-12);
  EXPECT_NEAR((r.normal - Vec3(0, 0, 1)).norm(), 0.0, 1e-12);
  EXPECT_EQ(r.flags, kGenericNormal | kInteriorContact);
  // Shifted along q0q1 past its end: no crossing.
  Pair ys = xs, ye = xe;
  for (int k = 0; k < 2; ++k) ys[k].y() += 0.7, ye[k].y() += 0.7;
  EXPECT_FALSE(continuous_collision(PairKind::EdgeEdge, ys, ye, 1e-3).hit);
}

TEST(TimeOfImpact, GradientMatchesFiniteDifferencesOfTheRoot) {
  test::Random rng(3);
  int checked = 0;
  for (int trial = 0; trial < 20; ++trial) {
    Pair xs, xe;
    falling_vertex(0.25, 0.25, xs, xe);
    for (int k = 0; k < 4; ++k) xs[k] += 0.02 * rng.vec3(), xe[k] += 0.02 * rng.vec3();
    const CCDResult r = continuous_collision(PairKind::VertexFace, xs, xe, 0.0);
    ASSERT_TRUE(r.hit);
    std::array<Vec3, 4> ds, de;
    time_of_impact_gradient(xs, xe, r.t, ds, de);
    Pair d;
    for (int k = 0; k < 4; ++k) d[k] = rng.vec3();
    auto root_near = [&](double eps) {
      Pair ye = xe;
      for (int k = 0; k < 4; ++k) ye[k] += eps * d[k];
      bool flat = false;
      double best = -1;
      for (double t : coplanarity_times(xs, ye, flat))
        if (best < 0 || std::abs(t - r.t) < std::abs(best - r.t)) best = t;
      return best;
    };
    const double eps = 1e-6;
    const double fd = (root_near(eps) - root_near(-eps)) / (2 * eps);
    double analytic = 0;
    for (int k = 0; k < 4; ++k) analytic += de[k].dot(d[k]);
    EXPECT_NEAR(analytic, fd, 1e-6 * (1 + std::abs(fd))) << "trial " << trial;
    ++checked;
  }
  EXPECT_EQ(checked, 20);
}

TEST(TimeOfImpact, StationaryRootHasNoGradient) {
  // The vertex touches the plane at t = 0.5 and turns back: a double root.
  const Pair xs = {Vec3(0.2, 0.2, 0.0), Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(0, 1, 0)};
  std::array<Vec3, 4> ds, de;
  time_of_impact_gradient(xs, xs, 0.5, ds, de);  // no motion: the cubic's derivative is 0
  for (int k = 0; k < 4; ++k) EXPECT_EQ(de[k].norm() + ds[k].norm(), 0.0);
}

TEST(Closest, PointTriangle) {
  std::array<double, 3> uvw;
  bool interior = false;
  const Vec3 a(0, 0, 0), b(1, 0, 0), c(0, 1, 0);
  EXPECT_NEAR(point_triangle_closest(Vec3(0.2, 0.2, 1), a, b, c, uvw, interior), 1.0, 1e-14);
  EXPECT_TRUE(interior);
  EXPECT_NEAR(uvw[0], 0.6, 1e-14);
  EXPECT_NEAR(uvw[1], 0.2, 1e-14);
  EXPECT_NEAR(uvw[2], 0.2, 1e-14);
  EXPECT_NEAR(point_triangle_closest(Vec3(2, 0, 0), a, b, c, uvw, interior), 1.0, 1e-14);
  EXPECT_FALSE(interior);
  EXPECT_NEAR(uvw[1], 1.0, 1e-14);  // the corner b
}

TEST(Closest, SegmentSegment) {
  double s = -1, r = -1;
  bool interior = false;
  EXPECT_NEAR(segment_segment_closest(Vec3(-1, 0, 1), Vec3(1, 0, 1), Vec3(0, -1, 0), Vec3(0, 1, 0),
                                      s, r, interior),
              1.0, 1e-14);
  EXPECT_TRUE(interior);
  EXPECT_NEAR(s, 0.5, 1e-14);
  EXPECT_NEAR(r, 0.5, 1e-14);
  EXPECT_NEAR(segment_segment_closest(Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(0, 1, 0), Vec3(1, 1, 0), s,
                                      r, interior),
              1.0, 1e-14);
  EXPECT_FALSE(interior);  // parallel
}

TEST(MayCollide, FarPairsAreRejectedNearOnesKept) {
  Pair xs, xe;
  falling_vertex(0.2, 0.2, xs, xe);
  EXPECT_TRUE(may_collide(PairKind::VertexFace, xs, xe, 1e-3));
  xs[0].z() = 10.0;
  xe[0].z() = 9.9;
  EXPECT_FALSE(may_collide(PairKind::VertexFace, xs, xe, 1e-3));
}

// may_collide's cheap ball bound rejects no pair that its exact start distance keeps: random
// pairs (neighbours in a plane, near misses, tiny and huge scales) around the reach, against the
// exact test written out here.
TEST(MayCollide, BallBoundKeepsEveryPairTheExactDistanceKeeps) {
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  int kept = 0, rejected = 0;
  for (int trial = 0; trial < 200000; ++trial) {
    const double scale = std::pow(10.0, -6 + trial % 9);
    const PairKind kind = trial % 2 ? PairKind::VertexFace : PairKind::EdgeEdge;
    Pair xs, xe;
    for (int k = 0; k < 4; ++k) {
      xs[k] = scale * Vec3(u(rng), u(rng), (trial % 3 ? 0.05 : 1.0) * u(rng));
      xe[k] = xs[k] + scale * 0.05 * std::abs(u(rng)) * Vec3(u(rng), u(rng), u(rng));
    }
    const double thickness = scale * 0.02 * std::abs(u(rng));
    double move = 0, size = 0;
    for (int k = 1; k < 4; ++k) {
      move = std::max(move, ((xe[k] - xs[k]) - (xe[0] - xs[0])).norm());
      size = std::max(size, (xs[k] - xs[0]).norm());
    }
    std::array<double, 3> uvw;
    double s, r;
    bool interior;
    const double d0 =
        std::sqrt(kind == PairKind::VertexFace
                      ? point_triangle_closest(xs[0], xs[1], xs[2], xs[3], uvw, interior)
                      : segment_segment_closest(xs[0], xs[1], xs[2], xs[3], s, r, interior));
    const bool exact =
        !(d0 > 2 * move + std::max(thickness, 1e-12 * size) + 1e-9 * std::max(size, 1e-300));
    ASSERT_EQ(may_collide(kind, xs, xe, thickness), exact) << "trial " << trial;
    (exact ? kept : rejected)++;
  }
  EXPECT_GT(kept, 10000);  // both outcomes well represented
  EXPECT_GT(rejected, 10000);
}

}  // namespace
}  // namespace diffcloth::collision
