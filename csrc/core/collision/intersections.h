// Static intersection check of a cloth mesh (and obstacles) at one instant: every edge that
// properly crosses a triangle, i.e. passes through the triangle's interior with its two end
// points strictly on opposite sides of the triangle's plane.
//
// Pairs tested: cloth edge - cloth triangle (pairs sharing a vertex skipped: they can only
// touch at that vertex, which the predicate does not count), cloth edge - obstacle triangle,
// obstacle edge - cloth triangle. With collision aliases (core/aliases.h), a cloth edge and a
// cloth triangle that share an aliased vertex (an end point of the edge and a corner of the
// triangle with one representative: the two sides of a seam) touch at it as well: the edge is
// judged from the triangle's corner, where a segment cannot properly cross the triangle, so the
// pair is skipped like one sharing the vertex. An edge lying on its seam twin, a sheet touching
// the other along the seam, is then no crossing; a sheet passing through the other beside the
// seam (edges and faces without a common representative) still is. The broad phase is the BVH of
// bvh.h over the primitives' boxes; the narrow phase is segment_crosses_triangle.
//
// Predicate: five orientation determinants, each counted as zero when its magnitude is at most
// kIntersectionTolerance times the product of the lengths of its three edge vectors (the
// Hadamard bound of the determinant, so the tolerance is relative and scale-free):
//   o(p) = det[b - a, c - a, p - a] for p = p0, p1: nonzero and of opposite signs;
//   det[p1 - p0, a - p0, b - p0], det[p1 - p0, b - p0, c - p0], det[p1 - p0, c - p0, a - p0]:
//   nonzero and of one sign (the line through the segment meets the open triangle).
// Touching contacts (an end point on the plane, the segment through a triangle edge or
// vertex, coplanar or degenerate primitives) are therefore not crossings. A determinant's
// rounding error is a few ulps of that bound, far below the tolerance.
#pragma once

#include <vector>

#include "core/aliases.h"
#include "core/collision/detection.h"

namespace diffcloth::collision {

// Relative tolerance of the orientation tests (see above).
inline constexpr double kIntersectionTolerance = 1e-12;

enum class IntersectionKind : int {
  kClothCloth = 0,             // cloth edge, cloth face
  kClothEdgeObstacleFace = 1,  // cloth edge, obstacle face
  kObstacleEdgeClothFace = 2,  // obstacle edge, cloth face
};

struct Intersection {
  long edge;  // row of the cloth edges (kinds 0, 1) or of obstacle_edges(obstacle faces) (2)
  long face;  // row of the cloth faces (kinds 0, 2) or of the obstacle faces (1)
  IntersectionKind kind;
};

// Whether segment p0 p1 properly crosses triangle a b c (the predicate above).
bool segment_crosses_triangle(const Vec3& p0, const Vec3& p1, const Vec3& a, const Vec3& b,
                              const Vec3& c, double tolerance = kIntersectionTolerance);

// The unique undirected edges (min, max) of a triangle list, sorted lexicographically (the
// order of diffcloth.collision.mesh_edges).
Edges obstacle_edges(const Faces& faces);

// Every crossing of cloth (x, faces, edges) and obstacle (obs_x, obs_faces; may be empty),
// sorted by kind, then edge, then face; aliases: the cloth's collision aliases, empty for none.
// Throws std::invalid_argument on indices out of range or an invalid alias map.
std::vector<Intersection> find_intersections(const Positions& x, const Faces& faces,
                                             const Edges& edges, const Positions& obs_x,
                                             const Faces& obs_faces,
                                             double tolerance = kIntersectionTolerance,
                                             const std::vector<int64_t>& aliases = {});

}  // namespace diffcloth::collision
