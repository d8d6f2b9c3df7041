#include "core/collision/intersections.h"

#include <Eigen/Geometry>
#include <algorithm>
#include <array>
#include <stdexcept>
#include <string>
#include <tuple>

namespace diffcloth::collision {

namespace {

// Sign of det[u, v, w]: +1, -1, or 0 within tolerance of |u| |v| |w|.
int orientation(const Vec3& u, const Vec3& v, const Vec3& w, double tolerance) {
  const double det = u.cross(v).dot(w);
  const double bound = tolerance * u.norm() * v.norm() * w.norm();
  if (det > bound) return 1;
  if (det < -bound) return -1;
  return 0;
}

template <class M>
void check_indices(const M& idx, long n, const char* name) {
  if (idx.size() == 0) return;
  if (idx.minCoeff() < 0 || idx.maxCoeff() >= n)
    throw std::invalid_argument(std::string(name) + ": expected vertex indices in [0, " +
                                std::to_string(n) + ")");
}

Vec3 row(const Positions& x, long i) { return x.row(i).transpose(); }

std::vector<AABB> edge_boxes(const Positions& x, const Edges& e) {
  std::vector<AABB> boxes(e.rows());
  for (long i = 0; i < e.rows(); ++i) {
    boxes[i].expand(row(x, e(i, 0)));
    boxes[i].expand(row(x, e(i, 1)));
  }
  return boxes;
}

std::vector<AABB> face_boxes(const Positions& x, const Faces& f) {
  std::vector<AABB> boxes(f.rows());
  for (long i = 0; i < f.rows(); ++i)
    for (int k = 0; k < 3; ++k) boxes[i].expand(row(x, f(i, k)));
  return boxes;
}

BVH tree(const std::vector<AABB>& boxes) {
  BVH t;
  t.build(boxes);
  return t;
}

}  // namespace

bool segment_crosses_triangle(const Vec3& p0, const Vec3& p1, const Vec3& a, const Vec3& b,
                              const Vec3& c, double tolerance) {
  const Vec3 ab = b - a, ac = c - a;
  const int s0 = orientation(ab, ac, p0 - a, tolerance);
  const int s1 = orientation(ab, ac, p1 - a, tolerance);
  if (s0 == 0 || s1 == 0 || s0 == s1) return false;
  const Vec3 d = p1 - p0, pa = a - p0, pb = b - p0, pc = c - p0;
  const int t0 = orientation(d, pa, pb, tolerance);
  if (t0 == 0) return false;
  return orientation(d, pb, pc, tolerance) == t0 && orientation(d, pc, pa, tolerance) == t0;
}

Edges obstacle_edges(const Faces& faces) {
  std::vector<std::array<long, 2>> e;
  e.reserve(3 * faces.rows());
  for (long i = 0; i < faces.rows(); ++i)
    for (int k = 0; k < 3; ++k) {
      const long u = faces(i, k), v = faces(i, (k + 1) % 3);
      e.push_back({std::min(u, v), std::max(u, v)});
    }
  std::sort(e.begin(), e.end());
  e.erase(std::unique(e.begin(), e.end()), e.end());
  Edges out(long(e.size()), 2);
  for (size_t i = 0; i < e.size(); ++i) out(long(i), 0) = e[i][0], out(long(i), 1) = e[i][1];
  return out;
}

std::vector<Intersection> find_intersections(const Positions& x, const Faces& faces,
                                             const Edges& edges, const Positions& obs_x,
                                             const Faces& obs_faces, double tolerance,
                                             const std::vector<int64_t>& aliases) {
  check_indices(faces, x.rows(), "faces");
  check_aliases(aliases, x.rows());
  const AliasMap alias(aliases);
  check_indices(edges, x.rows(), "edges");
  check_indices(obs_faces, obs_x.rows(), "obstacle_faces");
  const Edges obs_edges = obstacle_edges(obs_faces);

  std::vector<Intersection> out;
  // Tests edge e (of ex, en) against face f (of fx, ff) and records a crossing.
  auto test = [&](const Positions& ex, const Edges& en, long e, const Positions& fx,
                  const Faces& ff, long f, IntersectionKind kind) {
    if (segment_crosses_triangle(row(ex, en(e, 0)), row(ex, en(e, 1)), row(fx, ff(f, 0)),
                                 row(fx, ff(f, 1)), row(fx, ff(f, 2)), tolerance))
      out.push_back({e, f, kind});
  };

  const BVH etree = tree(edge_boxes(x, edges));
  const BVH ftree = tree(face_boxes(x, faces));
  BVH::pairs(etree, ftree, [&](int e, int f) {
    for (int i = 0; i < 2; ++i)
      for (int k = 0; k < 3; ++k)
        if (edges(e, i) == faces(f, k)) return;
    if (!alias.empty() &&
        (alias.shares(edges(e, 0), &faces(f, 0), 3) || alias.shares(edges(e, 1), &faces(f, 0), 3)))
      return;  // they touch at the aliased vertex (see intersections.h)
    test(x, edges, e, x, faces, f, IntersectionKind::kClothCloth);
  });
  if (obs_faces.rows() > 0) {
    const BVH obs_ftree = tree(face_boxes(obs_x, obs_faces));
    const BVH obs_etree = tree(edge_boxes(obs_x, obs_edges));
    BVH::pairs(etree, obs_ftree, [&](int e, int f) {
      test(x, edges, e, obs_x, obs_faces, f, IntersectionKind::kClothEdgeObstacleFace);
    });
    BVH::pairs(obs_etree, ftree, [&](int e, int f) {
      test(obs_x, obs_edges, e, x, faces, f, IntersectionKind::kObstacleEdgeClothFace);
    });
  }
  std::sort(out.begin(), out.end(), [](const Intersection& p, const Intersection& q) {
    return std::make_tuple(int(p.kind), p.edge, p.face) <
           std::make_tuple(int(q.kind), q.edge, q.face);
  });
  return out;
}

}  // namespace diffcloth::collision
