#include "core/proximity.h"

#include <algorithm>
#include <limits>
#include <stdexcept>

#include "core/collision/bvh.h"
#include "core/collision/mesh_trees.h"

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

// The closest candidate per (primitive, side); of equally close ones, the lowest index (so
// that the result does not depend on the order the candidates are found in).
struct Closest {
  double d = std::numeric_limits<double>::infinity();
  int64_t other = -1;
  void add(double dist, int64_t o) {
    if (dist < d || (dist == d && o < other)) d = dist, other = o;
  }
};

// A candidate for one primitive's side: node_prox (0), face_prox (1) or edge_prox (2).
struct Candidate {
  int list;
  int64_t slot;
  double d;
  int64_t other;
};

// The broad phase's trees, kept per thread from one call to the next (collision/mesh_trees.h).
struct ProximityTrees {
  collision::MeshTrees cloth, obstacle;
};

// Cloth trees are built anew after this many refits.
constexpr int kMaxTreeRefits = 64;
// Parts each query's traversal is cut into (BVH::split), the tasks of the pair tests.
constexpr size_t kQueryParts = 64;

// A tree query: the pairs of primitives of trees a and b (b null: a with itself, `same`) that
// overlap; `id` tells the candidate function which primitives they are.
struct Query {
  const BVH *a, *b;
  bool same;
  int id;
};

// Runs the queries' traversals as parallel tasks (each query split into parts): each task's
// candidate(list, query id, i, j) adds to its own list; the lists come back in task order.
template <class T, class Visit>
std::vector<std::vector<T>> run_queries(const std::vector<Query>& queries, const ParallelFor& pfor,
                                        const Visit& candidate) {
  struct Task {
    const Query* q;
    BVH::Part part;
  };
  std::vector<Task> tasks;
  for (const Query& q : queries)
    for (const BVH::Part& part : BVH::split(*q.a, q.b ? *q.b : *q.a, q.same, kQueryParts))
      tasks.push_back({&q, part});
  std::vector<std::vector<T>> found(tasks.size());
  run_tasks(pfor, static_cast<int64_t>(tasks.size()), [&](int64_t k) {
    const Query& q = *tasks[k].q;
    BVH::run_part(*q.a, q.b ? *q.b : *q.a, q.same, tasks[k].part,
                  [&](int i, int j) { candidate(found[k], q.id, i, j); });
  });
  return found;
}

// Cloth and obstacles as one mesh: vertices, faces and edges of the cloth first (the free
// primitives), then the obstacles' (indices offset).
struct Combined {
  int64_t n = 0, F = 0, E = 0;      // the cloth's counts
  std::vector<double> x;            // 3 (n + O)
  std::vector<int64_t> faces;       // 3 (F + G)
  std::vector<int64_t> edges;       // 2 (E + E_o)
  std::vector<int64_t> edge_faces;  // 2 (E + E_o)
  std::vector<double> vertex_area, face_area, edge_area;
  std::vector<V> face_n;  // at the geometry positions (cloth) or the positions (obstacles)
  // obstacle edges between coplanar faces and obstacle vertices all of whose faces are
  // coplanar (indices local to the obstacles): no feature of the surface
  std::vector<char> flat_edge, flat_vertex;
  int64_t num_vertices() const { return static_cast<int64_t>(x.size() / 3); }
  int64_t num_faces() const { return static_cast<int64_t>(faces.size() / 3); }
  int64_t num_edges() const { return static_cast<int64_t>(edges.size() / 2); }
};

Combined combine(const ProximityTopology& t, const double* x, const double* gx,
                 const ObstacleTopology* ob) {
  Combined c;
  c.n = t.num_vertices;
  c.F = static_cast<int64_t>(t.faces.size() / 3);
  c.E = static_cast<int64_t>(t.edges.size() / 2);
  c.x.assign(x, x + 3 * c.n);
  c.faces = t.faces, c.edges = t.edges, c.edge_faces = t.edge_faces;
  c.vertex_area = t.vertex_area, c.face_area = t.face_area, c.edge_area = t.edge_area;
  c.face_n.resize(c.F);
  for (int64_t f = 0; f < c.F; ++f) {
    const int64_t* v = &t.faces[3 * f];
    c.face_n[f] = unit(cross(load(gx, v[1]) - load(gx, v[0]), load(gx, v[2]) - load(gx, v[0])));
  }
  if (!ob || ob->num_vertices == 0) return c;
  const int64_t O = ob->num_vertices, G = static_cast<int64_t>(ob->faces.size() / 3);
  const int64_t Eo = static_cast<int64_t>(ob->edges.size() / 2);
  if (static_cast<int64_t>(ob->edge_faces.size()) != 2 * Eo)
    throw std::invalid_argument("obstacle topology: inconsistent sizes");
  c.x.insert(c.x.end(), ob->x, ob->x + 3 * O);
  std::vector<double> oarea(O, 0.0);
  for (int64_t f = 0; f < G; ++f) {
    const int64_t* v = &ob->faces[3 * f];
    const V nf =
        cross(load(ob->x, v[1]) - load(ob->x, v[0]), load(ob->x, v[2]) - load(ob->x, v[0]));
    const double a = 0.5 * std::sqrt(dot(nf, nf));
    for (int k = 0; k < 3; ++k) c.faces.push_back(v[k] + c.n), oarea[v[k]] += a / 3;
    c.face_area.push_back(a);
    c.face_n.push_back(unit(nf));
  }
  c.vertex_area.insert(c.vertex_area.end(), oarea.begin(), oarea.end());
  for (int64_t e = 0; e < Eo; ++e) {
    double a = 0;
    for (int s = 0; s < 2; ++s) {
      c.edges.push_back(ob->edges[2 * e + s] + c.n);
      const int64_t f = ob->edge_faces[2 * e + s];
      c.edge_faces.push_back(f < 0 ? -1 : f + c.F);
      if (f >= 0) a += c.face_area[c.F + f] / 3;
    }
    c.edge_area.push_back(a);
  }
  // Flat primitives: normals parallel to 1e-9 (rigid obstacles: the flags never change).
  auto parallel = [](const V& a, const V& b) {
    const V cr = cross(a, b);
    return dot(a, b) > 0 && dot(cr, cr) < 1e-18;
  };
  c.flat_edge.assign(Eo, 0);
  for (int64_t e = 0; e < Eo; ++e) {
    const int64_t f0 = ob->edge_faces[2 * e], f1 = ob->edge_faces[2 * e + 1];
    c.flat_edge[e] = f0 >= 0 && f1 >= 0 && parallel(c.face_n[c.F + f0], c.face_n[c.F + f1]);
  }
  c.flat_vertex.assign(O, 1);
  std::vector<int64_t> first_face(O, -1);
  for (int64_t f = 0; f < G; ++f)
    for (int k = 0; k < 3; ++k) {
      const int64_t v = ob->faces[3 * f + k];
      if (first_face[v] < 0)
        first_face[v] = f;
      else if (!parallel(c.face_n[c.F + first_face[v]], c.face_n[c.F + f]))
        c.flat_vertex[v] = 0;
    }
  // a vertex on the boundary of an open obstacle surface is a feature
  for (int64_t e = 0; e < Eo; ++e)
    if (ob->edge_faces[2 * e] < 0 || ob->edge_faces[2 * e + 1] < 0)
      c.flat_vertex[ob->edges[2 * e]] = c.flat_vertex[ob->edges[2 * e + 1]] = 0;
  return c;
}

// The continuous rules (proximity.h): every pair within 2 r at its true distance, each once,
// in a canonical order (kind, then the vertices).
std::vector<ProximityPair> continuous_pairs(const ProximityTopology& t, const Combined& c,
                                            const ObstacleTopology* ob, bool self_pairs, double r,
                                            const ParallelFor& pfor, ProximityTrees& trees,
                                            bool with_obstacles) {
  const int64_t n = c.n, F = c.F, E = c.E;
  const double* X = c.x.data();
  const double thick = 2 * r;
  const AliasMap alias(t.aliases);  // cloth vertices only: obstacle vertices are their own
  const bool aliased = !alias.empty();
  auto vertex_face = [&](std::vector<ProximityPair>& out, int64_t i, int64_t f) {
    const int64_t* fv = &c.faces[3 * f];
    if (fv[0] == i || fv[1] == i || fv[2] == i) return;
    if (aliased && alias.shares(i, fv, 3)) return;
    const V P[4] = {load(X, i), load(X, fv[0]), load(X, fv[1]), load(X, fv[2])};
    const ProximityGeometry<double> g = point_triangle_geometry(P);
    if (!g.ok || !(g.d < thick)) return;
    out.push_back({ProximityKind::PointTriangle,
                   {i, fv[0], fv[1], fv[2]},
                   std::min(c.vertex_area[i], c.face_area[f])});
  };
  auto edge_edge = [&](std::vector<ProximityPair>& out, int64_t a, int64_t b) {
    const int64_t* ea = &c.edges[2 * a];
    const int64_t* eb = &c.edges[2 * b];
    if (ea[0] == eb[0] || ea[0] == eb[1] || ea[1] == eb[0] || ea[1] == eb[1]) return;
    if (aliased && (alias.shares(ea[0], eb, 2) || alias.shares(ea[1], eb, 2))) return;
    const V P[4] = {load(X, ea[0]), load(X, ea[1]), load(X, eb[0]), load(X, eb[1])};
    const ProximityGeometry<double> g = segment_segment_geometry(P);
    if (!g.ok || !(g.d < thick)) return;
    out.push_back({ProximityKind::SegmentSegment,
                   {ea[0], ea[1], eb[0], eb[1]},
                   std::min(c.edge_area[a], c.edge_area[b])});
  };
  std::vector<Query> queries;
  if (self_pairs) {
    queries.push_back({&trees.cloth.vertices(), &trees.cloth.faces(), false, 0});
    queries.push_back({&trees.cloth.edges(), nullptr, true, 1});
  }
  if (with_obstacles) {
    queries.push_back({&trees.cloth.vertices(), &trees.obstacle.faces(), false, 2});
    queries.push_back({&trees.obstacle.vertices(), &trees.cloth.faces(), false, 3});
    queries.push_back({&trees.cloth.edges(), &trees.obstacle.edges(), false, 4});
  }
  auto candidate = [&](std::vector<ProximityPair>& out, int q, int i, int j) {
    switch (q) {
      case 0:
        return vertex_face(out, i, j);
      case 1:
        return edge_edge(out, std::min(i, j), std::max(i, j));
      case 2:
        return vertex_face(out, i, F + j);
      case 3:
        if (c.flat_vertex[i]) return;
        return vertex_face(out, n + i, j);
      default:
        if (c.flat_edge[j]) return;
        return edge_edge(out, i, E + j);
    }
  };
  const auto found = run_queries<ProximityPair>(queries, pfor, candidate);
  std::vector<ProximityPair> out;
  for (const auto& part : found) out.insert(out.end(), part.begin(), part.end());
  // A canonical order (the traversal's depends on the trees, which are rebuilt now and then):
  // the sums over the pairs in the step then do not depend on them.
  std::sort(out.begin(), out.end(), [](const ProximityPair& a, const ProximityPair& b) {
    return a.kind != b.kind ? a.kind < b.kind : a.verts < b.verts;
  });
  (void)ob;
  return out;
}

}  // namespace

std::vector<ProximityPair> proximity_pairs(const ProximityTopology& t, const double* x,
                                           const double* gx, const ObstacleTopology* ob,
                                           bool self_pairs, double r, bool absolute,
                                           const ParallelFor& pfor, bool reuse_trees,
                                           bool continuous) {
  const int64_t n = t.num_vertices;
  const int64_t F = static_cast<int64_t>(t.faces.size() / 3);
  const int64_t E = static_cast<int64_t>(t.edges.size() / 2);
  if (static_cast<int64_t>(t.edge_faces.size()) != 2 * E ||
      static_cast<int64_t>(t.face_area.size()) != F ||
      static_cast<int64_t>(t.vertex_area.size()) != n ||
      static_cast<int64_t>(t.edge_area.size()) != E)
    throw std::invalid_argument("proximity topology: inconsistent sizes");
  check_aliases(t.aliases, n);
  const Combined c = combine(t, x, gx, ob);
  const double* X = c.x.data();
  const double thick = 2 * r;

  // ArcSim's world-space node normals (mesh.cpp, compute_ws_data) of the cloth.
  std::vector<V> node_n(n);
  for (int64_t f = 0; f < F; ++f) {
    const int64_t* v = &t.faces[3 * f];
    for (int k = 0; k < 3; ++k) {
      const V p = load(gx, v[k]);
      const V e1 = load(gx, v[(k + 1) % 3]) - p, e2 = load(gx, v[(k + 2) % 3]) - p;
      node_n[v[k]] = node_n[v[k]] + cross(e1, e2) * (1.0 / (2 * dot(e1, e1) * dot(e2, e2)));
    }
  }
  for (V& a : node_n) a = unit(a);

  // Broad phase on boxes of the current positions, inflated by r: boxes overlap when the
  // primitives may be within 2 r. One tree per kind of primitive, cloth and obstacles apart.
  const bool with_obstacles = c.num_vertices() > n;
  collision::ThreadKept<ProximityTrees> kept;
  ProximityTrees& trees = kept.value;
  trees.cloth.fit(X, X, n, t.faces.data(), F, t.edges.data(), E, r, kMaxTreeRefits, reuse_trees);
  if (with_obstacles)
    trees.obstacle.fit(ob->x, ob->x, ob->num_vertices, ob->faces.data(),
                       static_cast<int64_t>(ob->faces.size() / 3), ob->edges.data(),
                       static_cast<int64_t>(ob->edges.size() / 2), r, 0, reuse_trees);
  if (continuous) return continuous_pairs(t, c, ob, self_pairs, r, pfor, trees, with_obstacles);
  const BVH &vtree = trees.cloth.vertices(), &ftree = trees.cloth.faces(),
            &etree = trees.cloth.edges();
  const BVH &ovtree = trees.obstacle.vertices(), &oftree = trees.obstacle.faces(),
            &oetree = trees.obstacle.edges();

  std::vector<Closest> node_prox(2 * n), face_prox(2 * F), edge_prox(2 * E);
  const AliasMap alias(t.aliases);
  const bool aliased = !alias.empty();

  // A vertex and a face (global indices); the cloth's primitives record it in `out`.
  auto vertex_face = [&](std::vector<Candidate>& out, int64_t i, int64_t f) {
    const int64_t* fv = &c.faces[3 * f];
    if (fv[0] == i || fv[1] == i || fv[2] == i) return;
    if (aliased && alias.shares(i, fv, 3)) return;
    const V P[4] = {load(X, i), load(X, fv[0]), load(X, fv[1]), load(X, fv[2])};
    // The face normal of the pair before it is turned towards the vertex decides the sides.
    const V nf = cross(P[2] - P[1], P[3] - P[1]);
    const ProximityGeometry<double> g = proximity_geometry(ProximityKind::VertexFace, P, absolute);
    if (!g.ok || g.d > thick) return;
    if (!(std::min({-g.w[1], -g.w[2], -g.w[3]}) >= -1e-6)) return;
    const V nu = unit(nf);
    if (i < n) out.push_back({0, 2 * i + (dot(nu, node_n[i]) >= 0 ? 0 : 1), g.d, f});
    if (f < F) out.push_back({1, 2 * f + (dot(nu * -1.0, c.face_n[f]) >= 0 ? 0 : 1), g.d, i});
  };

  // Is the point at parameter s of edge a within the wedge of edge b's faces?
  auto in_wedge = [&](double s, int64_t a, int64_t b) {
    const V p = load(X, c.edges[2 * a]) * (1 - s) + load(X, c.edges[2 * a + 1]) * s;
    for (int side = 0; side < 2; ++side) {
      const int64_t f = c.edge_faces[2 * b + side];
      if (f < 0) continue;
      const V x0 = load(X, c.edges[2 * b + side]), x1 = load(X, c.edges[2 * b + 1 - side]);
      if (!(stp(x1 - x0, c.face_n[f], p - x0) >= 0)) return false;
    }
    return true;
  };
  // Two edges (global indices, a a cloth edge).
  auto edge_edge = [&](std::vector<Candidate>& out, int64_t a, int64_t b) {
    const int64_t* ea = &c.edges[2 * a];
    const int64_t* eb = &c.edges[2 * b];
    if (ea[0] == eb[0] || ea[0] == eb[1] || ea[1] == eb[0] || ea[1] == eb[1]) return;
    if (aliased && (alias.shares(ea[0], eb, 2) || alias.shares(ea[1], eb, 2))) return;
    const V P[4] = {load(X, ea[0]), load(X, ea[1]), load(X, eb[0]), load(X, eb[1])};
    const ProximityGeometry<double> g = proximity_geometry(ProximityKind::EdgeEdge, P, absolute);
    if (!g.ok || g.d > thick) return;
    if (!(std::min({g.w[0], g.w[1], -g.w[2], -g.w[3]}) >= -1e-6)) return;
    if (!in_wedge(g.w[1], a, b) || !in_wedge(-g.w[3], b, a)) return;
    // ArcSim's side labels use the normal of the two edge directions, before turning.
    const V nu = unit(cross(P[1] - P[0], P[3] - P[2]));
    out.push_back({2, 2 * a + (dot(nu, node_n[ea[0]] + node_n[ea[1]]) >= 0 ? 0 : 1), g.d, b});
    if (b < E)
      out.push_back(
          {2, 2 * b + (dot(nu * -1.0, node_n[eb[0]] + node_n[eb[1]]) >= 0 ? 0 : 1), g.d, a});
  };

  // The queries, their traversals cut into parts (a fixed cut, whatever the threads) run as
  // tasks, each collecting its candidates apart; the closest per primitive and side is then
  // the same in any order.
  std::vector<Query> queries;
  if (self_pairs) {
    queries.push_back({&vtree, &ftree, false, 0});
    queries.push_back({&etree, nullptr, true, 1});
  }
  if (with_obstacles) {
    queries.push_back({&vtree, &oftree, false, 2});
    queries.push_back({&ovtree, &ftree, false, 3});
    queries.push_back({&etree, &oetree, false, 4});
  }
  auto candidate = [&](std::vector<Candidate>& out, int q, int i, int j) {
    switch (q) {
      case 0:
        return vertex_face(out, i, j);
      case 1:
        return edge_edge(out, i, j);
      case 2:
        return vertex_face(out, i, F + j);
      case 3:
        return vertex_face(out, n + i, j);
      default:
        return edge_edge(out, i, E + j);
    }
  };
  const auto found = run_queries<Candidate>(queries, pfor, candidate);
  std::vector<Closest>* lists[3] = {&node_prox, &face_prox, &edge_prox};
  for (const std::vector<Candidate>& part : found)
    for (const Candidate& cd : part) (*lists[cd.list])[cd.slot].add(cd.d, cd.other);

  std::vector<ProximityPair> out;
  auto vf = [&](int64_t i, int64_t f) {
    const int64_t* fv = &c.faces[3 * f];
    out.push_back({ProximityKind::VertexFace,
                   {i, fv[0], fv[1], fv[2]},
                   std::min(c.vertex_area[i], c.face_area[f])});
  };
  for (int64_t i = 0; i < n; ++i)
    for (int s = 0; s < 2; ++s)
      if (node_prox[2 * i + s].d < thick) vf(i, node_prox[2 * i + s].other);
  for (int64_t e = 0; e < E; ++e)
    for (int s = 0; s < 2; ++s) {
      const Closest& cl = edge_prox[2 * e + s];
      if (!(cl.d < thick)) continue;
      const int64_t o = cl.other;
      out.push_back({ProximityKind::EdgeEdge,
                     {c.edges[2 * e], c.edges[2 * e + 1], c.edges[2 * o], c.edges[2 * o + 1]},
                     std::min(c.edge_area[e], c.edge_area[o])});
    }
  for (int64_t f = 0; f < F; ++f)
    for (int s = 0; s < 2; ++s)
      if (face_prox[2 * f + s].d < thick) vf(face_prox[2 * f + s].other, f);
  return out;
}

}  // namespace diffcloth
