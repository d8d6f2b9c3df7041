#include "core/collision/ccd.h"

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <limits>

namespace diffcloth::collision {

namespace {

constexpr double kEps = std::numeric_limits<double>::epsilon();

double clamp01(double x) { return std::min(1.0, std::max(0.0, x)); }

struct Relative {  // positions relative to P0 at t = 0 and their velocities
  Vec3 x[3], v[3];
  double scale;  // bound of |f| on [0, 1]
};

Relative relative(const std::array<Vec3, 4>& xs, const std::array<Vec3, 4>& xe) {
  Relative r;
  r.scale = 1;
  for (int i = 0; i < 3; ++i) {
    r.x[i] = xs[i + 1] - xs[0];
    r.v[i] = (xe[i + 1] - xe[0]) - r.x[i];
    r.scale *= r.x[i].norm() + r.v[i].norm();
  }
  return r;
}

double eval(const Relative& r, double t) {
  const Vec3 a = r.x[0] + t * r.v[0], b = r.x[1] + t * r.v[1], c = r.x[2] + t * r.v[2];
  return a.dot(b.cross(c));
}

// Real roots of A t^2 + B t + C in (0, 1).
void quadratic_roots_open01(double A, double B, double C, std::vector<double>& out) {
  auto push = [&](double t) {
    if (t > 0 && t < 1 && std::isfinite(t)) out.push_back(t);
  };
  if (std::abs(A) <= 1e-14 * (std::abs(B) + std::abs(C))) {
    if (B != 0) push(-C / B);
    return;
  }
  const double disc = B * B - 4 * A * C;
  if (disc < 0) return;
  const double q = -0.5 * (B + std::copysign(std::sqrt(disc), B));
  push(q / A);
  if (q != 0) push(C / q);
}

double point_segment_closest(const Vec3& p, const Vec3& a, const Vec3& b, double& s) {
  const Vec3 ab = b - a;
  const double l2 = ab.squaredNorm();
  s = l2 > 0 ? clamp01((p - a).dot(ab) / l2) : 0.0;
  return (p - (a + s * ab)).squaredNorm();
}

}  // namespace

std::array<double, 4> coplanarity_cubic(const std::array<Vec3, 4>& xs,
                                        const std::array<Vec3, 4>& xe) {
  const Relative r = relative(xs, xe);
  const Vec3 &x1 = r.x[0], &x2 = r.x[1], &x3 = r.x[2];
  const Vec3 &v1 = r.v[0], &v2 = r.v[1], &v3 = r.v[2];
  return {v1.dot(v2.cross(v3)), x1.dot(v2.cross(v3)) + v1.dot(x2.cross(v3)) + v1.dot(v2.cross(x3)),
          v1.dot(x2.cross(x3)) + x1.dot(v2.cross(x3)) + x1.dot(x2.cross(v3)), x1.dot(x2.cross(x3))};
}

std::vector<double> coplanarity_times(const std::array<Vec3, 4>& xs, const std::array<Vec3, 4>& xe,
                                      bool& identically_zero) {
  const Relative r = relative(xs, xe);
  const auto k = coplanarity_cubic(xs, xe);
  const double tol = 64 * kEps * r.scale;
  identically_zero = std::abs(k[0]) <= tol && std::abs(k[1]) <= tol && std::abs(k[2]) <= tol &&
                     std::abs(k[3]) <= tol;
  std::vector<double> roots;
  if (identically_zero) return roots;

  // Split [0, 1] where f' = 3a t^2 + 2b t + c vanishes: f is monotone on each piece.
  std::vector<double> breaks = {0.0};
  quadratic_roots_open01(3 * k[0], 2 * k[1], k[2], breaks);
  std::sort(breaks.begin() + 1, breaks.end());
  breaks.push_back(1.0);
  for (size_t i = 0; i + 1 < breaks.size(); ++i) {
    double l = breaks[i], rr = breaks[i + 1];
    double fl = eval(r, l), fr = eval(r, rr);
    if (std::abs(fl) <= tol) {  // touching or crossing at a break (t = 0, double roots)
      roots.push_back(l);
      continue;
    }
    if (std::abs(fr) <= tol || (fl > 0) == (fr > 0)) continue;
    for (int it = 0; it < 200 && rr - l > 4 * kEps * std::max(1.0, rr); ++it) {
      const double mid = 0.5 * (l + rr), fm = eval(r, mid);
      if (fm == 0) {
        l = rr = mid;
        break;
      }
      if ((fm > 0) == (fl > 0))
        l = mid, fl = fm;
      else
        rr = mid;
    }
    roots.push_back(0.5 * (l + rr));
  }
  if (std::abs(eval(r, 1.0)) <= tol) roots.push_back(1.0);
  std::sort(roots.begin(), roots.end());
  roots.erase(std::unique(roots.begin(), roots.end(),
                          [](double a, double b) { return std::abs(a - b) <= 1e-14; }),
              roots.end());
  return roots;
}

double point_triangle_closest(const Vec3& p, const Vec3& a, const Vec3& b, const Vec3& c,
                              std::array<double, 3>& uvw, bool& interior) {
  const Vec3 ab = b - a, ac = c - a, ap = p - a;
  const Vec3 n = ab.cross(ac);
  const double n2 = n.squaredNorm();
  interior = false;
  if (n2 > 1e-24 * ab.squaredNorm() * ac.squaredNorm() && n2 > 0) {
    const double v = ap.cross(ac).dot(n) / n2, w = ab.cross(ap).dot(n) / n2, u = 1 - v - w;
    if (u >= 0 && v >= 0 && w >= 0) {
      uvw = {u, v, w};
      interior = true;
      return (p - (a + v * ab + w * ac)).squaredNorm();
    }
  }
  // Outside (or a degenerate triangle): the nearest of the three edges.
  double s;
  double best = point_segment_closest(p, a, b, s);
  uvw = {1 - s, s, 0};
  double d = point_segment_closest(p, b, c, s);
  if (d < best) best = d, uvw = {0, 1 - s, s};
  d = point_segment_closest(p, c, a, s);
  if (d < best) best = d, uvw = {s, 0, 1 - s};
  return best;
}

double segment_segment_closest(const Vec3& p0, const Vec3& p1, const Vec3& q0, const Vec3& q1,
                               double& s, double& r, bool& interior) {
  const Vec3 d1 = p1 - p0, d2 = q1 - q0, w = p0 - q0;
  const double a = d1.squaredNorm(), e = d2.squaredNorm(), f = d2.dot(w);
  const double tiny = 1e-300;
  interior = false;
  if (a <= tiny && e <= tiny) {
    s = r = 0;
  } else if (a <= tiny) {
    s = 0;
    r = clamp01(f / e);
  } else {
    const double c = d1.dot(w);
    if (e <= tiny) {
      r = 0;
      s = clamp01(-c / a);
    } else {
      const double b = d1.dot(d2), denom = a * e - b * b;
      const bool parallel = denom <= 1e-14 * a * e;
      const double s_free = parallel ? 0.0 : (b * f - c * e) / denom;
      s = clamp01(s_free);
      const double r_free = (b * s + f) / e;
      r = r_free;
      if (r < 0) {
        r = 0;
        s = clamp01(-c / a);
      } else if (r > 1) {
        r = 1;
        s = clamp01((b - c) / a);
      }
      interior = !parallel && s_free > 0 && s_free < 1 && r_free > 0 && r_free < 1;
    }
  }
  return ((p0 + s * d1) - (q0 + r * d2)).squaredNorm();
}

bool may_collide(PairKind kind, const std::array<Vec3, 4>& xs, const std::array<Vec3, 4>& xe,
                 double thickness) {
  // Conservative: relative to P0, no point moves more than `move`, so the pair's distance
  // changes by at most 2 move over the step; a pair farther apart than that plus the thickness
  // at the start can come into contact at no time. Most candidate pairs of a BVH query end
  // here, before the cubic (and before the sampling of pairs that stay coplanar).
  // (The largest of norms as the root of the largest squared norm: the same value, one root.)
  double move2 = 0, size2 = 0;
  for (int k = 1; k < 4; ++k) {
    move2 = std::max(move2, ((xe[k] - xs[k]) - (xe[0] - xs[0])).squaredNorm());
    size2 = std::max(size2, (xs[k] - xs[0]).squaredNorm());
  }
  const double move = std::sqrt(move2), size = std::sqrt(size2);
  const double margin = 1e-9 * std::max(size, 1e-300);
  const double reach = 2 * move + std::max(thickness, 1e-12 * size) + margin;
  // First a cheaper lower bound on the start distance, from a ball around each primitive (the
  // vertex itself and the triangle's centroid, or each edge's midpoint, with the distance to
  // its farthest vertex): a pair whose balls are farther apart than the reach is as far by
  // the exact distance below. The bound is taken only a further margin past the reach, far
  // more than its rounding, so it rejects no pair that the exact test keeps. Most of a flat
  // cloth's candidate pairs (neighbours in the plane) end here.
  Vec3 c0, c1;
  double radii;
  if (kind == PairKind::VertexFace) {
    c0 = xs[0];
    c1 = (xs[1] + xs[2] + xs[3]) / 3.0;
    radii = std::sqrt(std::max(
        {(xs[1] - c1).squaredNorm(), (xs[2] - c1).squaredNorm(), (xs[3] - c1).squaredNorm()}));
  } else {
    c0 = 0.5 * (xs[0] + xs[1]);
    c1 = 0.5 * (xs[2] + xs[3]);
    radii =
        0.5 * (std::sqrt((xs[1] - xs[0]).squaredNorm()) + std::sqrt((xs[3] - xs[2]).squaredNorm()));
  }
  const double apart = reach + margin + radii;
  if ((c1 - c0).squaredNorm() > apart * apart) return false;
  std::array<double, 3> uvw;
  double s_, r_;
  bool interior_;
  const double d0 =
      std::sqrt(kind == PairKind::VertexFace
                    ? point_triangle_closest(xs[0], xs[1], xs[2], xs[3], uvw, interior_)
                    : segment_segment_closest(xs[0], xs[1], xs[2], xs[3], s_, r_, interior_));
  return !(d0 > reach);
}

CCDResult continuous_collision(PairKind kind, const std::array<Vec3, 4>& xs,
                               const std::array<Vec3, 4>& xe, double thickness,
                               const std::array<Vec3, 4>* xe_step, bool mesh_rules) {
  CCDResult res;
  if (!may_collide(kind, xs, xe, thickness)) return res;
  bool flat = false;
  std::vector<double> times = coplanarity_times(xs, xe, flat);
  if (flat)
    for (int i = 0; i <= 32; ++i) times.push_back(i / 32.0);
  double L = 0;
  for (int k = 0; k < 4; ++k) L = std::max({L, (xs[k] - xs[0]).norm(), (xe[k] - xe[0]).norm()});
  // A pair counts as in contact strictly inside the thickness: the response puts constrained
  // pairs at exactly the thickness, and re-detecting them there would add the same satisfied
  // constraint every round without end.
  const double reach = std::max(thickness * (1.0 - 1e-6), 1e-12 * L);

  for (double t : times) {
    std::array<Vec3, 4> P;
    for (int k = 0; k < 4; ++k) P[k] = xs[k] + t * (xe[k] - xs[k]);
    std::array<double, 4> w;
    double d2;
    bool interior = false;
    Vec3 n_face;
    double face_norm, face_ref;
    if (kind == PairKind::VertexFace) {
      std::array<double, 3> uvw;
      d2 = point_triangle_closest(P[0], P[1], P[2], P[3], uvw, interior);
      w = {1.0, -uvw[0], -uvw[1], -uvw[2]};
      res.bary = {uvw[1], uvw[2]};
      const Vec3 e1 = P[2] - P[1], e2 = P[3] - P[1];
      n_face = e1.cross(e2);
      face_norm = n_face.norm();
      face_ref = e1.norm() * e2.norm();
    } else {
      double s, r;
      d2 = segment_segment_closest(P[0], P[1], P[2], P[3], s, r, interior);
      w = {1 - s, s, -(1 - r), -r};
      res.bary = {s, r};
      const Vec3 e1 = P[1] - P[0], e2 = P[3] - P[2];
      n_face = e1.cross(e2);
      face_norm = n_face.norm();
      face_ref = e1.norm() * e2.norm();
    }
    if (!(d2 <= reach * reach)) continue;

    auto combo = [&](const std::array<Vec3, 4>& X) {
      Vec3 s = Vec3::Zero();
      for (int k = 0; k < 4; ++k) s += w[k] * X[k];
      return s;
    };
    const Vec3 sep_t = combo(P), sep_0 = combo(xs), motion = combo(xe) - sep_0;
    Vec3 n;
    res.flags = interior ? kInteriorContact : 0;
    const double tiny = 1e-12 * std::max(L, 1e-300);
    const double s0 = sep_0.norm();
    const bool face_ok = face_norm > 1e-9 * face_ref && face_norm > 0;
    // Between meshes, nearly parallel edges make no edge-edge impact (ccd.h, mesh_rules).
    if (mesh_rules && kind == PairKind::EdgeEdge && !(face_norm > kParallelSine * face_ref))
      continue;
    // A contact point clamped to the boundary (a vertex beside a face, edges meeting near an
    // endpoint) whose face normal or edge cross product is far (over 60 degrees) from the
    // direction that separated the two points at the start is no impact of this pair: edges
    // that meet at their endpoints can have any cross product, and two such pairs can ask for
    // opposite sides of a plane the pair does not cross (an infeasible QP, which sent cloth
    // metres away). The vertex of such a contact meets the faces around the other primitive,
    // whose vertex-face pairs hold it.
    if (face_ok && !interior && s0 > tiny && std::abs(n_face.dot(sep_0)) < 0.5 * face_norm * s0)
      continue;
    if (face_ok) {
      n = n_face / face_norm;
      res.flags |= kGenericNormal;
    } else if (sep_t.norm() > 1e-12 * L && sep_t.norm() > 0) {
      n = sep_t.normalized();
    } else if (sep_0.norm() > 1e-12 * L && sep_0.norm() > 0) {
      n = sep_0.normalized();
    } else if (motion.norm() > 0) {
      n = -motion.normalized();
    } else {
      n = Vec3::UnitZ();
    }
    // Orientation: the start side is positive. A pair that is coplanar at the start (side 0)
    // but apart within that plane (a sliver's apex next to its base, flat neighbours of a flat
    // cloth) has nothing to resolve along n: the constraint n . sep >= thickness would push it
    // out of its own plane, and two such pairs can ask for opposite sides (an infeasible QP).
    // Only a pair that touches at the start is oriented against its motion.
    const double side = n.dot(sep_0);
    if (std::abs(side) > tiny) {
      if (side < 0) n = -n;
    } else if (sep_0.norm() > tiny) {
      continue;
    } else {
      // Against the motion of the whole step (not of this response round: a round that moved
      // the pair to the other side must not flip the constraint).
      const Vec3 step_motion = xe_step ? Vec3(combo(*xe_step) - sep_0) : motion;
      if (n.dot(step_motion.squaredNorm() > 0 ? step_motion : motion) > 0) n = -n;
    }
    // An impact needs the pair to move towards each other along n (always so for a crossing at
    // t > 0 from the start side); resting or separating pairs are no impacts.
    if (!(n.dot(motion) < -tiny)) continue;
    res.hit = true;
    res.t = t;
    res.normal = n;
    res.weights = w;
    return res;
  }
  return res;
}

CCDResult continuous_collision_arcsim(PairKind kind, const std::array<Vec3, 4>& xs,
                                      const std::array<Vec3, 4>& xe) {
  CCDResult res;
  bool flat = false;
  const std::vector<double> times = coplanarity_times(xs, xe, flat);
  if (flat) return res;  // no isolated coplanarity time
  for (double t : times) {
    std::array<Vec3, 4> P;
    for (int k = 0; k < 4; ++k) P[k] = xs[k] + t * (xe[k] - xs[k]);
    Vec3 n;
    std::array<double, 4> w;
    if (kind == PairKind::VertexFace) {
      const Vec3 y0 = P[1] - P[0], y1 = P[2] - P[0], y2 = P[3] - P[0];
      n = (y1 - y0).cross(y2 - y0);
      if (n.squaredNorm() < 1e-6) continue;
      n.normalize();
      if (std::abs(y0.dot(n)) > 1e-6) continue;
      const double b0 = y1.dot(y2.cross(n)), b1 = y2.dot(y0.cross(n)), b2 = y0.dot(y1.cross(n));
      const double inv = 1.0 / (b0 + b1 + b2);
      w = {1.0, -b0 * inv, -b1 * inv, -b2 * inv};
      if (!(std::min({-w[1], -w[2], -w[3]}) >= -1e-6)) continue;
      res.bary = {-w[2], -w[3]};
    } else {
      const Vec3 e0 = P[1] - P[0], e1 = P[3] - P[2];
      n = e0.cross(e1);
      if (n.squaredNorm() < 1e-6) continue;
      n.normalize();
      if (std::abs((P[2] - P[0]).dot(n)) > 1e-6) continue;
      const double a0 = (P[3] - P[1]).dot((P[2] - P[1]).cross(n));
      const double a1 = (P[2] - P[0]).dot((P[3] - P[0]).cross(n));
      const double c0 = (P[3] - P[1]).dot((P[3] - P[0]).cross(n));
      const double c1 = (P[2] - P[0]).dot((P[2] - P[1]).cross(n));
      w = {a0 / (a0 + a1), a1 / (a0 + a1), -c0 / (c0 + c1), -c1 / (c0 + c1)};
      if (!(std::min({w[0], w[1], -w[2], -w[3]}) >= -1e-6)) continue;
      res.bary = {w[1], -w[3]};
    }
    Vec3 motion = Vec3::Zero();
    for (int k = 0; k < 4; ++k) motion += w[k] * (xe[k] - xs[k]);
    if (n.dot(motion) > 0) n = -n;
    res.hit = true;
    res.t = t;
    res.normal = n;
    res.weights = w;
    res.flags = kGenericNormal | kInteriorContact;
    return res;
  }
  return res;
}

void time_of_impact_gradient(const std::array<Vec3, 4>& xs, const std::array<Vec3, 4>& xe, double t,
                             std::array<Vec3, 4>& dt_dxs, std::array<Vec3, 4>& dt_dxe) {
  std::array<Vec3, 4> P, dP;
  for (int k = 0; k < 4; ++k) P[k] = xs[k] + t * (xe[k] - xs[k]);
  const Vec3 y1 = P[1] - P[0], y2 = P[2] - P[0], y3 = P[3] - P[0];
  dP[1] = y2.cross(y3);
  dP[2] = y3.cross(y1);
  dP[3] = y1.cross(y2);
  dP[0] = -(dP[1] + dP[2] + dP[3]);
  double fdot = 0;
  for (int k = 0; k < 4; ++k) fdot += dP[k].dot(xe[k] - xs[k]);
  const double scale = relative(xs, xe).scale;
  for (int k = 0; k < 4; ++k) dt_dxs[k] = dt_dxe[k] = Vec3::Zero();
  if (!(std::abs(fdot) > 64 * kEps * scale)) return;
  for (int k = 0; k < 4; ++k) {
    dt_dxs[k] = -(1 - t) / fdot * dP[k];
    dt_dxe[k] = -t / fdot * dP[k];
  }
}

}  // namespace diffcloth::collision
