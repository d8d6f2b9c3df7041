// Small helpers shared by the C++ unit tests: a seeded random source and pair construction.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <array>
#include <random>

#include "core/collision/ccd.h"

namespace diffcloth::test {

using collision::Vec3;
using Pair = std::array<Vec3, 4>;

class Random {
 public:
  explicit Random(unsigned seed) : gen_(seed) {}
  double uniform(double lo = 0.0, double hi = 1.0) {
    return std::uniform_real_distribution<double>(lo, hi)(gen_);
  }
  double normal() { return std::normal_distribution<double>(0.0, 1.0)(gen_); }
  Vec3 vec3() { return Vec3(normal(), normal(), normal()); }
  long index(long n) { return std::uniform_int_distribution<long>(0, n - 1)(gen_); }
  Eigen::VectorXd vector(long n) {
    Eigen::VectorXd v(n);
    for (long i = 0; i < n; ++i) v[i] = normal();
    return v;
  }

 private:
  std::mt19937 gen_;
};

// Positions of a pair at time t of its straight-line motion.
inline Pair at_time(const Pair& xs, const Pair& xe, double t) {
  Pair p;
  for (int k = 0; k < 4; ++k) p[k] = xs[k] + t * (xe[k] - xs[k]);
  return p;
}

// det[P1 - P0, P2 - P0, P3 - P0]: zero when the four points are coplanar.
inline double coplanarity(const Pair& p) {
  return (p[1] - p[0]).dot((p[2] - p[0]).cross(p[3] - p[0]));
}

}  // namespace diffcloth::test
