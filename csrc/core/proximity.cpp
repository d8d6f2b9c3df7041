#include "core/proximity.h"

#include <algorithm>
#include <limits>
#include <stdexcept>

#include "core/collision/bvh.h"

namespace diffcloth {

namespace {

using V = V3<double>;
using collision::AABB;
using collision::BVH;

inline V load(const double* p, int64_t i) { return V(p[3 * i], p[3 * i + 1], p[3 * i + 2]); }
inline Eigen::Vector3d eig(const V& a) { return Eigen::Vector3d(a.x, a.y, a.z); }
inline V unit(const V& a) {
  const double l = std::sqrt(dot(a, a));
  return l > 0 ? a * (1.0 / l) : a;
}

// The closest candidate per (primitive, side); ties keep the first one found.
struct Closest {
  double d = std::numeric_limits<double>::infinity();
  int64_t other = -1;
  void add(double dist, int64_t o) {
    if (dist < d) d = dist, other = o;
  }
};

}  // namespace

std::vector<ProximityPair> proximity_pairs(const ProximityTopology& t, const double* x,
                                           const double* gx, double r) {
  const int64_t n = t.num_vertices;
  const int64_t F = static_cast<int64_t>(t.faces.size() / 3);
  const int64_t E = static_cast<int64_t>(t.edges.size() / 2);
  if (static_cast<int64_t>(t.edge_faces.size()) != 2 * E ||
      static_cast<int64_t>(t.face_area.size()) != F ||
      static_cast<int64_t>(t.vertex_area.size()) != n ||
      static_cast<int64_t>(t.edge_area.size()) != E)
    throw std::invalid_argument("proximity topology: inconsistent sizes");
  const double thick = 2 * r;

  // ArcSim's world-space normals (mesh.cpp, compute_ws_data) at the geometry positions.
  std::vector<V> face_n(F), node_n(n);
  for (int64_t f = 0; f < F; ++f) {
    const int64_t* v = &t.faces[3 * f];
    face_n[f] = unit(cross(load(gx, v[1]) - load(gx, v[0]), load(gx, v[2]) - load(gx, v[0])));
    for (int k = 0; k < 3; ++k) {
      const V p = load(gx, v[k]);
      const V e1 = load(gx, v[(k + 1) % 3]) - p, e2 = load(gx, v[(k + 2) % 3]) - p;
      node_n[v[k]] = node_n[v[k]] + cross(e1, e2) * (1.0 / (2 * dot(e1, e1) * dot(e2, e2)));
    }
  }
  for (V& a : node_n) a = unit(a);

  // Broad phase on boxes of the current positions, inflated by r: boxes overlap when the
  // primitives may be within 2 r.
  auto box_of = [&](const int64_t* v, int count) {
    AABB b;
    for (int k = 0; k < count; ++k) b.expand(eig(load(x, v[k])));
    b.inflate(r);
    return b;
  };
  std::vector<AABB> vbox(n), fbox(F), ebox(E);
  for (int64_t i = 0; i < n; ++i) vbox[i] = box_of(&i, 1);
  for (int64_t f = 0; f < F; ++f) fbox[f] = box_of(&t.faces[3 * f], 3);
  for (int64_t e = 0; e < E; ++e) ebox[e] = box_of(&t.edges[2 * e], 2);
  BVH vtree, ftree, etree;
  vtree.build(vbox);
  ftree.build(fbox);
  etree.build(ebox);

  std::vector<Closest> node_prox(2 * n), face_prox(2 * F), edge_prox(2 * E);

  BVH::pairs(vtree, ftree, [&](int i, int f) {
    const int64_t* fv = &t.faces[3 * f];
    if (fv[0] == i || fv[1] == i || fv[2] == i) return;
    const V X[4] = {load(x, i), load(x, fv[0]), load(x, fv[1]), load(x, fv[2])};
    // The face normal of the pair before it is turned towards the vertex decides the sides.
    const V nf = cross(X[2] - X[1], X[3] - X[1]);
    const ProximityGeometry<double> g = proximity_geometry(ProximityKind::VertexFace, X);
    if (!g.ok || g.d > thick) return;
    if (!(std::min({-g.w[1], -g.w[2], -g.w[3]}) >= -1e-6)) return;
    const V n = unit(nf);
    node_prox[2 * i + (dot(n, node_n[i]) >= 0 ? 0 : 1)].add(g.d, f);
    face_prox[2 * f + (dot(n * -1.0, face_n[f]) >= 0 ? 0 : 1)].add(g.d, i);
  });

  // Is the point at parameter s of edge a within the wedge of edge b's faces?
  auto in_wedge = [&](double s, int64_t a, int64_t b) {
    const V p = load(x, t.edges[2 * a]) * (1 - s) + load(x, t.edges[2 * a + 1]) * s;
    for (int side = 0; side < 2; ++side) {
      const int64_t f = t.edge_faces[2 * b + side];
      if (f < 0) continue;
      const V x0 = load(x, t.edges[2 * b + side]), x1 = load(x, t.edges[2 * b + 1 - side]);
      if (!(stp(x1 - x0, face_n[f], p - x0) >= 0)) return false;
    }
    return true;
  };
  etree.self_pairs([&](int a, int b) {
    const int64_t* ea = &t.edges[2 * a];
    const int64_t* eb = &t.edges[2 * b];
    if (ea[0] == eb[0] || ea[0] == eb[1] || ea[1] == eb[0] || ea[1] == eb[1]) return;
    const V X[4] = {load(x, ea[0]), load(x, ea[1]), load(x, eb[0]), load(x, eb[1])};
    const ProximityGeometry<double> g = proximity_geometry(ProximityKind::EdgeEdge, X);
    if (!g.ok || g.d > thick) return;
    if (!(std::min({g.w[0], g.w[1], -g.w[2], -g.w[3]}) >= -1e-6)) return;
    if (!in_wedge(g.w[1], a, b) || !in_wedge(-g.w[3], b, a)) return;
    // ArcSim's side labels use the normal of the two edge directions, before turning.
    const V n = unit(cross(X[1] - X[0], X[3] - X[2]));
    const V na = node_n[ea[0]] + node_n[ea[1]], nb = node_n[eb[0]] + node_n[eb[1]];
    edge_prox[2 * a + (dot(n, na) >= 0 ? 0 : 1)].add(g.d, b);
    edge_prox[2 * b + (dot(n * -1.0, nb) >= 0 ? 0 : 1)].add(g.d, a);
  });

  std::vector<ProximityPair> out;
  auto vf = [&](int64_t i, int64_t f) {
    const int64_t* fv = &t.faces[3 * f];
    out.push_back({ProximityKind::VertexFace,
                   {i, fv[0], fv[1], fv[2]},
                   std::min(t.vertex_area[i], t.face_area[f])});
  };
  for (int64_t i = 0; i < n; ++i)
    for (int s = 0; s < 2; ++s)
      if (node_prox[2 * i + s].d < thick) vf(i, node_prox[2 * i + s].other);
  for (int64_t e = 0; e < E; ++e)
    for (int s = 0; s < 2; ++s) {
      const Closest& c = edge_prox[2 * e + s];
      if (!(c.d < thick)) continue;
      const int64_t o = c.other;
      out.push_back({ProximityKind::EdgeEdge,
                     {t.edges[2 * e], t.edges[2 * e + 1], t.edges[2 * o], t.edges[2 * o + 1]},
                     std::min(t.edge_area[e], t.edge_area[o])});
    }
  for (int64_t f = 0; f < F; ++f)
    for (int s = 0; s < 2; ++s)
      if (face_prox[2 * f + s].d < thick) vf(face_prox[2 * f + s].other, f);
  return out;
}

}  // namespace diffcloth
