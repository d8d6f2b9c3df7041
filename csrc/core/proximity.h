// ArcSim's proximity constraints (Narain et al. 2012; the paper's code, proximity.cpp and
// constraint.cpp): repulsion between parts of the cloth closer than twice the repulsion
// thickness r, entering the implicit solve as one-sided penalties with friction.
//
// A constraint joins four vertices: a vertex and a face (VF: p; a, b, c) or two edges
// (EE: p0, p1; q0, q1). Its normal n and weights w come from the positions at the start of
// the step (`proximity_geometry`), its value is d = sum_k w_k n . x_k = |distance|, and
//     E = m k v^3 / (6 r),  v = max(r - d, 0),   k = collision_stiffness * area,
// m = 1 but for the mollified edge pairs below. Friction (IneqCon::friction) and the
// projection of pairs closer than the projection thickness (IneqCon::project) use the same n
// and w.
//
// Two sets of rules (proximity_pairs). ArcSim's (kinds VertexFace and EdgeEdge): a vertex over
// the face's interior at its plane distance, two edges whose lines' closest points fall within
// both segments at the lines' distance, the closest pair per primitive and side. A pair then
// appears or vanishes with a non-zero penalty where the vertex leaves the face, the closest
// points an edge or another pair becomes the closest: the step's result jumps there. The
// continuous rules (kinds PointTriangle and SegmentSegment): every vertex-face and edge-edge
// pair within 2 r at its true distance, to the closest point of the triangle or between the
// segments (clamped to their boundaries), so that a pair's distance, normal and weights change
// continuously with the positions and a pair enters or leaves only where its penalty is zero;
// near-parallel edges, whose closest points are not unique, are faded out by IPC's mollifier
// m = (c / e)(2 - c / e) for c = |e_a x e_b|^2 < e = 1e-3 |e_a|^2 |e_b|^2 (their contact is
// held by the vertex-face pairs at their ends).
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

#include "core/aliases.h"
#include "core/parallel.h"
#include "core/vec3.h"

namespace diffcloth {

enum class ProximityKind : int64_t {
  VertexFace = 0,      // ArcSim's: the vertex over the face, the plane's distance
  EdgeEdge = 1,        // ArcSim's: the lines' closest points within the segments
  PointTriangle = 2,   // the distance to the closest point of the triangle
  SegmentSegment = 3,  // the distance between the segments, mollified near parallel
};
constexpr int64_t kNumProximityKinds = 4;

// Normal (unit, pointing from the second primitive to the first), weights and value d >= 0
// of a proximity pair at positions X (VF: vertex, then the face's corners; EE: the two
// edges), as ArcSim's signed_vf_distance / signed_ee_distance with the normal turned so that
// d = sum_k w_k n . X_k is the (non-negative) distance. `ok` is false for a degenerate pair:
// with `absolute`, a triangle or an edge cross product with squared norm below 1e-6 (m^4,
// ArcSim's threshold, which also drops every pair of a mesh finer than about 3 cm); else one
// whose cross product is below 1e-3 of the product of its two lengths (sine of the angle).
template <class T>
struct ProximityGeometry {
  V3<T> n;
  T w[4];
  T d;
  T m = T(1.0);  // the mollifier of near-parallel segment pairs (1 for the other kinds)
  bool ok;
};

template <class T>
inline T stp(const V3<T>& u, const V3<T>& v, const V3<T>& w) {
  return dot(u, cross(v, w));
}

template <class T>
inline bool degenerate_cross(const V3<T>& a, const V3<T>& b, const V3<T>& n, bool absolute) {
  const double n2 = value(dot(n, n));
  return absolute ? n2 < 1e-6 : n2 < 1e-6 * value(dot(a, a)) * value(dot(b, b));
}

// Normal, weights and distance from the closest points: n = (P - Q) / |P - Q|, w from the
// points' barycentric coordinates; not ok when they (nearly) coincide.
template <class T>
inline void from_closest_points(const V3<T>& P, const V3<T>& Q, ProximityGeometry<T>* g,
                                double scale2) {
  const V3<T> diff = P - Q;
  const T d2 = dot(diff, diff);
  g->ok = value(d2) > 1e-24 * scale2;
  if (!g->ok) return;
  g->d = safe_sqrt(d2);
  g->n = diff * (1.0 / g->d);
}

// The point-triangle distance: X[0] the point, X[1..3] the triangle (Ericson, Real-Time
// Collision Detection, 5.1.5: the Voronoi region of the closest point decides the formula, the
// formulas are smooth within a region and agree on its boundary).
template <class T>
inline ProximityGeometry<T> point_triangle_geometry(const V3<T> X[4]) {
  ProximityGeometry<T> g;
  const V3<T>&p = X[0], &a = X[1], &b = X[2], &c = X[3];
  const V3<T> ab = b - a, ac = c - a, ap = p - a;
  const V3<T> nf = cross(ab, ac);
  const double scale2 = value(dot(ab, ab)) + value(dot(ac, ac));
  g.ok = value(dot(nf, nf)) > 1e-12 * scale2 * scale2;  // a (nearly) degenerate triangle
  if (!g.ok) return g;
  const T d1 = dot(ab, ap), d2 = dot(ac, ap);
  const V3<T> bp = p - b;
  const T d3 = dot(ab, bp), d4 = dot(ac, bp);
  const V3<T> cp = p - c;
  const T d5 = dot(ab, cp), d6 = dot(ac, cp);
  const T va = d3 * d6 - d5 * d4, vb = d5 * d2 - d1 * d6, vc = d1 * d4 - d3 * d2;
  T b0(1.0), b1(0.0), b2(0.0);  // barycentric coordinates of the closest point
  if (value(d1) <= 0 && value(d2) <= 0) {
  } else if (value(d3) >= 0 && value(d4) <= value(d3)) {
    b0 = T(0.0), b1 = T(1.0);
  } else if (value(vc) <= 0 && value(d1) >= 0 && value(d3) <= 0) {
    const T s = d1 / (d1 - d3);
    b0 = 1.0 - s, b1 = s;
  } else if (value(d6) >= 0 && value(d5) <= value(d6)) {
    b0 = T(0.0), b2 = T(1.0);
  } else if (value(vb) <= 0 && value(d2) >= 0 && value(d6) <= 0) {
    const T s = d2 / (d2 - d6);
    b0 = 1.0 - s, b2 = s;
  } else if (value(va) <= 0 && value(d4 - d3) >= 0 && value(d5 - d6) >= 0) {
    const T s = (d4 - d3) / ((d4 - d3) + (d5 - d6));
    b0 = T(0.0), b1 = 1.0 - s, b2 = s;
  } else {  // the interior: the plane's distance, along the face normal
    const T inv = 1.0 / (va + vb + vc);
    b1 = vb * inv, b2 = vc * inv, b0 = 1.0 - b1 - b2;
    const V3<T> nu = nf * (1.0 / safe_sqrt(dot(nf, nf)));
    T h = dot(ap, nu);
    g.n = nu;
    if (value(h) < 0) g.n = nu * (-1.0), h = -h;
    g.d = h;
    g.ok = value(h) * value(h) > 1e-24 * scale2;
    g.w[0] = T(1.0), g.w[1] = -b0, g.w[2] = -b1, g.w[3] = -b2;
    return g;
  }
  from_closest_points(p, a * b0 + b * b1 + c * b2, &g, scale2);
  g.w[0] = T(1.0), g.w[1] = -b0, g.w[2] = -b1, g.w[3] = -b2;
  return g;
}

// The segment-segment distance: X[0..1] and X[2..3] the segments (Ericson 5.1.9, the clamped
// parameters), with the mollifier of near-parallel segments.
template <class T>
inline ProximityGeometry<T> segment_segment_geometry(const V3<T> X[4]) {
  ProximityGeometry<T> g;
  const V3<T> d1 = X[1] - X[0], d2 = X[3] - X[2], r = X[0] - X[2];
  const T a = dot(d1, d1), e = dot(d2, d2), f = dot(d2, r);
  const double scale2 = value(a) + value(e);
  g.ok = value(a) > 1e-24 * scale2 && value(e) > 1e-24 * scale2;
  if (!g.ok) return g;
  const V3<T> cr = cross(d1, d2);
  const T c2 = dot(cr, cr), eps = 1e-3 * a * e;
  if (value(c2) < value(eps)) {
    const T q = c2 / eps;
    g.m = q * (2.0 - q);
  }
  if (!(value(g.m) > 0)) {
    g.ok = false;
    return g;
  }
  const T c = dot(d1, r), b = dot(d1, d2);
  const T denom = a * e - b * b;  // = c2 >= 0
  T s(0.0), t(0.0);
  if (value(denom) > 0) {
    s = (b * f - c * e) / denom;
    if (value(s) < 0) s = T(0.0);
    if (value(s) > 1) s = T(1.0);
  }
  t = (b * s + f) / e;
  if (value(t) < 0) {
    t = T(0.0);
    s = -c / a;
    if (value(s) < 0) s = T(0.0);
    if (value(s) > 1) s = T(1.0);
  } else if (value(t) > 1) {
    t = T(1.0);
    s = (b - c) / a;
    if (value(s) < 0) s = T(0.0);
    if (value(s) > 1) s = T(1.0);
  }
  from_closest_points(X[0] + d1 * s, X[2] + d2 * t, &g, scale2);
  g.w[0] = 1.0 - s, g.w[1] = s, g.w[2] = t - 1.0, g.w[3] = -t;
  return g;
}

template <class T>
inline ProximityGeometry<T> proximity_geometry(ProximityKind kind, const V3<T> X[4],
                                               bool absolute) {
  if (kind == ProximityKind::PointTriangle) return point_triangle_geometry(X);
  if (kind == ProximityKind::SegmentSegment) return segment_segment_geometry(X);
  ProximityGeometry<T> g;
  T h;
  if (kind == ProximityKind::VertexFace) {
    const V3<T> y0 = X[1] - X[0], y1 = X[2] - X[0], y2 = X[3] - X[0];
    V3<T> n = cross(y1 - y0, y2 - y0);
    const T n2 = dot(n, n);
    g.ok = !degenerate_cross(y1 - y0, y2 - y0, n, absolute);
    if (!g.ok) return g;
    n = n * (1.0 / safe_sqrt(n2));
    h = -dot(y0, n);
    const T b0 = stp(y1, y2, n), b1 = stp(y2, y0, n), b2 = stp(y0, y1, n);
    const T inv = 1.0 / (b0 + b1 + b2);
    g.w[0] = T(1.0);
    g.w[1] = -b0 * inv;
    g.w[2] = -b1 * inv;
    g.w[3] = -b2 * inv;
    g.n = n;
  } else {
    const V3<T>&x0 = X[0], &x1 = X[1], &y0 = X[2], &y1 = X[3];
    V3<T> n = cross(x1 - x0, y1 - y0);
    const T n2 = dot(n, n);
    g.ok = !degenerate_cross(x1 - x0, y1 - y0, n, absolute);
    if (!g.ok) return g;
    n = n * (1.0 / safe_sqrt(n2));
    h = -dot(y0 - x0, n);
    const T a0 = stp(y1 - x1, y0 - x1, n), a1 = stp(y0 - x0, y1 - x0, n);
    const T b0 = stp(y1 - x1, y1 - x0, n), b1 = stp(y0 - x0, y0 - x1, n);
    const T ia = 1.0 / (a0 + a1), ib = 1.0 / (b0 + b1);
    g.w[0] = a0 * ia;
    g.w[1] = a1 * ia;
    g.w[2] = -b0 * ib;
    g.w[3] = -b1 * ib;
    g.n = n;
  }
  if (value(h) < 0.0) {
    g.n = g.n * (-1.0);
    h = -h;
  }
  g.d = h;
  return g;
}

// One proximity constraint as ArcSim builds it.
struct ProximityPair {
  ProximityKind kind;
  std::array<int64_t, 4> verts;
  double area;  // min of the two primitives' areas (a third of the adjacent rest faces)
};

// The cloth's connectivity as ArcSim holds it.
struct ProximityTopology {
  int64_t num_vertices = 0;
  std::vector<int64_t> faces;       // 3F, counter-clockwise
  std::vector<int64_t> edges;       // 2E, oriented as in the first face that holds the edge
  std::vector<int64_t> edge_faces;  // 2E: the face running edges[2e] -> edges[2e+1], the other
                                    // (-1 on the boundary)
  std::vector<double> face_area;    // F, rest
  std::vector<double> vertex_area;  // n: a third of the adjacent rest faces
  std::vector<double> edge_area;    // E: a third of the adjacent rest faces
  // n representatives of the collision aliases (core/aliases.h), or empty (none): pairs whose
  // primitives share a representative are skipped as pairs sharing a vertex are
  std::vector<int64_t> aliases;
};

// Obstacle meshes for the cloth-obstacle pairs: their positions at the start of the step and
// their connectivity (indices local to the obstacles; in the pairs, obstacle vertex j is n + j).
// Their areas and normals are those of these positions (ArcSim's area() of a non-free
// primitive).
struct ObstacleTopology {
  int64_t num_vertices = 0;
  const double* x = nullptr;        // 3 O
  std::vector<int64_t> faces;       // 3G
  std::vector<int64_t> edges;       // 2 E_o
  std::vector<int64_t> edge_faces;  // 2 E_o, as in ProximityTopology
};

// The constraints at positions x, by the rules of `continuous`.
//
// ArcSim's (proximity.cpp, proximity_constraints; `continuous` false): every vertex-face and
// edge-edge pair that shares no vertex (nor an alias, topo.aliases), is within 2 r of each other
// with the vertex over the face (the closest points of the lines on both edges, within the wedges
// of the edges' faces), and is not degenerate (`absolute`: see proximity_geometry); of these, per
// cloth vertex, edge and face and per side (the sign of the pair's normal against the primitive's
// normal), the closest one. The normals of cloth vertices, faces and edges are those at
// `geometry_x` (ArcSim's world-space data, refreshed only after the implicit solve and after
// collisions). A pair found from both of its primitives yields two constraints, as there. Of
// equally close candidates the one of lowest index is kept.
//
// The continuous rules (`continuous` true): every vertex-face pair (PointTriangle) and every
// edge-edge pair (SegmentSegment) that shares no vertex (nor an alias, topo.aliases), at a true
// distance below 2 r, each once, not degenerate and, for edges, not parallel (mollifier > 0); an
// obstacle's flat primitives (an edge between coplanar faces, a vertex all of whose faces are
// coplanar) make no pairs: they are no feature of its surface, and the pairs of the faces around
// them hold the contact. `geometry_x` and `absolute` are not used.
//
// `self_pairs`: cloth-cloth pairs; `obstacles` (may be null): cloth-obstacle pairs (a cloth
// vertex and an obstacle face, an obstacle vertex and a cloth face, a cloth and an obstacle
// edge), whose area is the smaller of the two primitives'. The pair tests run as tasks of
// `pfor`; the broad phase's trees are kept per thread from one call to the next (a static
// obstacle keeps its trees, a moving one has them refitted; `reuse_trees` false builds them
// anew). Neither changes the pairs or their order.
std::vector<ProximityPair> proximity_pairs(const ProximityTopology& topo, const double* x,
                                           const double* geometry_x,
                                           const ObstacleTopology* obstacles, bool self_pairs,
                                           double repulsion_thickness, bool absolute,
                                           const ParallelFor& pfor = serial_loop,
                                           bool reuse_trees = true, bool continuous = false);

}  // namespace diffcloth
