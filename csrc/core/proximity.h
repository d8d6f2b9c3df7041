// ArcSim's proximity constraints (Narain et al. 2012; the paper's code, proximity.cpp and
// constraint.cpp): repulsion between parts of the cloth closer than twice the repulsion
// thickness r, entering the implicit solve as one-sided penalties with friction.
//
// A constraint joins four vertices: a vertex and a face (VF: p; a, b, c) or two edges
// (EE: p0, p1; q0, q1). Its normal n and weights w come from the positions at the start of
// the step (`proximity_geometry`), its value is d = sum_k w_k n . x_k = |distance|, and
//     E = k v^3 / (6 r),  v = max(r - d, 0),   k = collision_stiffness * area.
// Friction (IneqCon::friction) and the projection of pairs closer than the projection
// thickness (IneqCon::project) use the same n and w.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

#include "core/parallel.h"
#include "core/vec3.h"

namespace diffcloth {

enum class ProximityKind : int64_t { VertexFace = 0, EdgeEdge = 1 };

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

template <class T>
inline ProximityGeometry<T> proximity_geometry(ProximityKind kind, const V3<T> X[4],
                                               bool absolute) {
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

// The constraints ArcSim creates at positions x (proximity.cpp, proximity_constraints): every
// vertex-face and edge-edge pair that shares no vertex, is within 2 r of each other with the
// vertex over the face (the closest points of the lines on both edges, within the wedges of
// the edges' faces), and is not degenerate (`absolute`: see proximity_geometry); of these, per
// cloth vertex, edge and face and per side (the sign of the pair's normal against the
// primitive's normal), the closest one. The normals of cloth vertices, faces and edges are those
// at `geometry_x` (ArcSim's world-space data, refreshed only after the implicit solve and after
// collisions). A pair found from both of its primitives yields two constraints, as there.
// `self_pairs`: cloth-cloth pairs; `obstacles` (may be null): cloth-obstacle pairs (a cloth
// vertex and an obstacle face, an obstacle vertex and a cloth face, a cloth and an obstacle
// edge), whose area is the smaller of the two primitives'. Of equally close candidates the
// one of lowest index is kept. The pair tests run as tasks of `pfor`; the broad phase's trees
// are kept per thread from one call to the next (a static obstacle keeps its trees, a moving
// one has them refitted; `reuse_trees` false builds them anew). Neither changes the pairs.
std::vector<ProximityPair> proximity_pairs(const ProximityTopology& topo, const double* x,
                                           const double* geometry_x,
                                           const ObstacleTopology* obstacles, bool self_pairs,
                                           double repulsion_thickness, bool absolute,
                                           const ParallelFor& pfor = serial_loop,
                                           bool reuse_trees = true);

}  // namespace diffcloth
