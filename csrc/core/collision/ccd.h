// Continuous collision detection by the coplanarity cubic (Liang, Lin, Koltun 2019, sec. 3.3-3.4).
//
// A pair is four points moving on straight lines from xs[k] (t = 0) to xe[k] (t = 1):
//   vertex-face (VF): (p, a, b, c), vertex p against triangle abc;
//   edge-edge  (EE): (p0, p1, q0, q1), edge p0p1 against edge q0q1.
// The times of coplanarity solve det[P1 - P0, P2 - P0, P3 - P0](t) = a t^3 + b t^2 + c t + d = 0.
// The impact is the earliest root in [0, 1] at which the primitives are within `thickness` of
// each other (in the plane they share then). When the cubic vanishes identically (the pair moves
// in one plane), 33 evenly spaced times are tested instead and the first in contact is taken.
#pragma once

#include <Eigen/Core>
#include <array>
#include <vector>

namespace diffcloth::collision {

using Vec3 = Eigen::Vector3d;

enum class PairKind : int { VertexFace = 0, EdgeEdge = 1 };

// Bits of CCDResult::flags.
constexpr int kGenericNormal = 1;    // normal from the face (VF) / the edge cross product (EE)
constexpr int kInteriorContact = 2;  // barycentrics (VF) / edge parameters (EE) not clamped

struct CCDResult {
  bool hit = false;
  double t = 0;                     // time of impact in [0, 1]
  Vec3 normal = Vec3::Zero();       // unit; sum_k w_k n . P_k(0) >= 0 (start side is positive)
  std::array<double, 4> weights{};  // VF: (1, -u, -v, -w); EE: (1 - a, a, -(1 - b), -b)
  std::array<double, 2> bary{};     // VF: (v, w) for b, c (u = 1 - v - w); EE: (a, b)
  int flags = 0;
};

std::array<double, 4> coplanarity_cubic(const std::array<Vec3, 4>& xs,
                                        const std::array<Vec3, 4>& xe);

// Roots of the cubic in [0, 1], sorted; `identically_zero` is set when all coefficients vanish
// to within roundoff of the geometry scale.
std::vector<double> coplanarity_times(const std::array<Vec3, 4>& xs, const std::array<Vec3, 4>& xe,
                                      bool& identically_zero);

// False when the pair is too far apart at the start to come within `thickness` during the
// motion (a bound on its relative motion); continuous_collision finds no impact then.
bool may_collide(PairKind kind, const std::array<Vec3, 4>& xs, const std::array<Vec3, 4>& xe,
                 double thickness);

// `xe_step`: where the pair is at the end of the whole step when `xe` is the end of a later
// response round (orients a pair that touches at t = 0); nullptr when `xe` is that end.
// `mesh_rules`: the pair is part of meshes whose vertex-face pairs are tested too, and an
// edge-edge pair that is nearly parallel at its contact (sine below kParallelSine) is no
// impact: its contact point slides along the overlap with the edges' last digits, so its
// constraint would jump with them, while the vertex-face impacts of its end points, which a
// crossing of the surfaces passes through, hold the contact.
constexpr double kParallelSine = 1e-3;
CCDResult continuous_collision(PairKind kind, const std::array<Vec3, 4>& xs,
                               const std::array<Vec3, 4>& xe, double thickness,
                               const std::array<Vec3, 4>* xe_step = nullptr,
                               bool mesh_rules = false);

// ArcSim's narrow phase (collision.cpp, collision_test): the earliest coplanarity time in
// [0, 1] at which the pair actually meets: the vertex projects inside the triangle (VF), or
// the closest points of the two lines lie on both edges (EE), each to within 1e-6 in the
// weights; pairs whose triangle or edge cross product has a squared norm below 1e-6 m^4 are
// skipped, as there. The normal opposes the pair's relative motion. No thickness: near misses
// are left to the repulsion forces.
CCDResult continuous_collision_arcsim(PairKind kind, const std::array<Vec3, 4>& xs,
                                      const std::array<Vec3, 4>& xe);

// dt/dxs and dt/dxe of a simple root t by implicit differentiation of the cubic; zero where
// the derivative of the cubic vanishes (a double root has no derivative).
void time_of_impact_gradient(const std::array<Vec3, 4>& xs, const std::array<Vec3, 4>& xe, double t,
                             std::array<Vec3, 4>& dt_dxs, std::array<Vec3, 4>& dt_dxe);

// Closest point of triangle abc to p: barycentrics (u, v, w) of a, b, c; robust to degenerate
// triangles. Returns the squared distance; `interior` is set when no clamping happened.
double point_triangle_closest(const Vec3& p, const Vec3& a, const Vec3& b, const Vec3& c,
                              std::array<double, 3>& uvw, bool& interior);

// Closest points of segments p0p1 and q0q1 at parameters (s, r); robust to parallel and
// zero-length segments. Returns the squared distance.
double segment_segment_closest(const Vec3& p0, const Vec3& p1, const Vec3& q0, const Vec3& q1,
                               double& s, double& r, bool& interior);

}  // namespace diffcloth::collision
