// Torch op of the proximity detection (ArcSim's repulsion constraints, core/proximity.h).
//
//  proximity_pairs(x, geometry_x, faces, edges, edge_faces, face_area, vertex_area, edge_area,
//                  obstacle_x, obstacle_faces, obstacle_edges, obstacle_edge_faces,
//                  repulsion_thickness, self_pairs, absolute, reuse_trees=True,
//                  continuous=False, aliases=None)
//      -> (verts (P, 4) int64, kind (P,) int64, area (P,))
//      x, geometry_x (n, 3) float64; faces (F, 3), edges (E, 2) oriented as in their first
//      face, edge_faces (E, 2) (the face running edges[e, 0] -> edges[e, 1], the other; -1 on
//      the boundary) int64; face_area (F,), vertex_area (n,), edge_area (E,) rest areas (m^2);
//      obstacle_x (O, 3), obstacle_faces (G, 3), obstacle_edges (E_o, 2), obstacle_edge_faces
//      (E_o, 2) the same for the obstacles (O = 0: none), whose vertices are n + j in `verts`;
//      repulsion_thickness r > 0 (m); self_pairs: cloth-cloth pairs; absolute: ArcSim's
//      absolute threshold of degenerate pairs. Pairs within 2 r. reuse_trees: the broad phase's
//      trees kept from the previous call on this thread (refitted, or kept as they are for an
//      obstacle that did not move); false builds them anew (the same pairs). The pair tests
//      run on torch's intra-op threads (the same pairs for any number). continuous: the
//      continuous rules (every pair within 2 r at its true distance, kinds 2 and 3) instead of
//      ArcSim's (kinds 0 and 1); see core/proximity.h. aliases None or (n,) int64: each cloth
//      vertex's representative, the collision aliases of a seam (core/aliases.h): pairs of
//      primitives sharing one are skipped. Not differentiable (a discrete choice).
//
//  proximity_pairs_batch(x, geometry_x, ..., obstacle_x, ..., aliases=None)
//      -> (verts (B, P, 4), kind (B, P), area (B, P), count (B,) int64)
//      The same for B scenes of one mesh: x, geometry_x (B, n, 3), obstacle_x (B, O, 3),
//      aliases None or (B, n) (a row of vertex i -> i: none); the mesh data shared. Each scene's
//      rows are those proximity_pairs gives it, padded with zeros to the most pairs P; count
//      says how many are its own. The scenes run in parallel on torch's threads, each one's
//      tests serial (the same pairs).
//
//  proximity_pairs_batch_last_seconds() -> float[]
//      Each scene's search time in this thread's last proximity_pairs_batch (not an output of
//      the op, so that its outputs depend on its inputs alone).
#include <torch/library.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/parallel.h"
#include "core/proximity.h"
#include "ops/collision_ops.h"
#include "ops/torch_parallel.h"

namespace diffcloth {
namespace {

using at::Tensor;

void check(const Tensor& t, const char* name, at::ScalarType dtype, int64_t rows, int64_t cols) {
  TORCH_CHECK_VALUE(t.defined() && t.device().is_cpu(), name, ": expected a CPU tensor");
  TORCH_CHECK_TYPE(t.scalar_type() == dtype, name, ": expected dtype ", dtype, ", got ",
                   t.scalar_type());
  const bool ok = cols < 0 ? t.dim() == 1 && (rows < 0 || t.size(0) == rows)
                           : t.dim() == 2 && (rows < 0 || t.size(0) == rows) && t.size(1) == cols;
  TORCH_CHECK_VALUE(
      ok, name, ": expected shape (", rows < 0 ? std::string("*") : std::to_string(rows),
      cols < 0 ? std::string(",)") : ", " + std::to_string(cols) + ")", ", got ", t.sizes());
}

template <class T>
std::vector<T> copy(const Tensor& t) {
  const Tensor c = t.contiguous();
  const T* p = c.data_ptr<T>();
  return std::vector<T>(p, p + c.numel());
}

// The cloth's connectivity (checked, copied) with the aliases `aliases` (empty: none).
ProximityTopology cloth_topology(int64_t n, const Tensor& faces, const Tensor& edges,
                                 const Tensor& edge_faces, const Tensor& face_area,
                                 const Tensor& vertex_area, const Tensor& edge_area) {
  check(faces, "faces", at::kLong, -1, 3);
  check(edges, "edges", at::kLong, -1, 2);
  const int64_t F = faces.size(0), E = edges.size(0);
  check(edge_faces, "edge_faces", at::kLong, E, 2);
  check(face_area, "face_area", at::kDouble, F, -1);
  check(vertex_area, "vertex_area", at::kDouble, n, -1);
  check(edge_area, "edge_area", at::kDouble, E, -1);
  ProximityTopology t;
  t.num_vertices = n;
  t.faces = copy<int64_t>(faces);
  t.edges = copy<int64_t>(edges);
  t.edge_faces = copy<int64_t>(edge_faces);
  t.face_area = copy<double>(face_area);
  t.vertex_area = copy<double>(vertex_area);
  t.edge_area = copy<double>(edge_area);
  for (int64_t v : t.faces)
    TORCH_CHECK_VALUE(v >= 0 && v < n, "faces: vertex index ", v, " out of range [0, ", n, ")");
  for (int64_t v : t.edges)
    TORCH_CHECK_VALUE(v >= 0 && v < n, "edges: vertex index ", v, " out of range [0, ", n, ")");
  for (int64_t f : t.edge_faces)
    TORCH_CHECK_VALUE(f >= -1 && f < F, "edge_faces: face index ", f, " out of range [-1, ", F,
                      ")");
  return t;
}

// The obstacles' connectivity (checked, copied) of O vertices; the positions are set per call.
ObstacleTopology obstacle_topology(int64_t O, const Tensor& obstacle_faces,
                                   const Tensor& obstacle_edges,
                                   const Tensor& obstacle_edge_faces) {
  check(obstacle_faces, "obstacle_faces", at::kLong, -1, 3);
  check(obstacle_edges, "obstacle_edges", at::kLong, -1, 2);
  check(obstacle_edge_faces, "obstacle_edge_faces", at::kLong, obstacle_edges.size(0), 2);
  ObstacleTopology ob;
  ob.num_vertices = O;
  ob.faces = copy<int64_t>(obstacle_faces);
  ob.edges = copy<int64_t>(obstacle_edges);
  ob.edge_faces = copy<int64_t>(obstacle_edge_faces);
  const int64_t G = obstacle_faces.size(0);
  for (int64_t v : ob.faces)
    TORCH_CHECK_VALUE(v >= 0 && v < O, "obstacle_faces: vertex index ", v, " out of range [0, ", O,
                      ")");
  for (int64_t v : ob.edges)
    TORCH_CHECK_VALUE(v >= 0 && v < O, "obstacle_edges: vertex index ", v, " out of range [0, ", O,
                      ")");
  for (int64_t f : ob.edge_faces)
    TORCH_CHECK_VALUE(f >= -1 && f < G, "obstacle_edge_faces: face index ", f,
                      " out of range [-1, ", G, ")");
  return ob;
}

void check_repulsion_thickness(double r) {
  TORCH_CHECK_VALUE(std::isfinite(r) && r > 0,
                    "repulsion_thickness: expected a positive finite value, got ", r);
}

// Writes `pairs` into rows [0, P) of verts (4 per row), kind and area.
void write_pairs(const std::vector<ProximityPair>& pairs, int64_t* vp, int64_t* kp, double* ap) {
  const int64_t P = static_cast<int64_t>(pairs.size());
  for (int64_t c = 0; c < P; ++c) {
    for (int k = 0; k < 4; ++k) vp[4 * c + k] = pairs[c].verts[k];
    kp[c] = static_cast<int64_t>(pairs[c].kind);
    ap[c] = pairs[c].area;
  }
}

std::tuple<Tensor, Tensor, Tensor> proximity_pairs_op(
    const Tensor& x, const Tensor& geometry_x, const Tensor& faces, const Tensor& edges,
    const Tensor& edge_faces, const Tensor& face_area, const Tensor& vertex_area,
    const Tensor& edge_area, const Tensor& obstacle_x, const Tensor& obstacle_faces,
    const Tensor& obstacle_edges, const Tensor& obstacle_edge_faces, double repulsion_thickness,
    bool self_pairs, bool absolute, bool reuse_trees, bool continuous,
    const std::optional<Tensor>& aliases) {
  check(x, "x", at::kDouble, -1, 3);
  const int64_t n = x.size(0);
  check(geometry_x, "geometry_x", at::kDouble, n, 3);
  check_repulsion_thickness(repulsion_thickness);
  TORCH_CHECK_VALUE(ops::all_finite(x), "x contains NaN or Inf");
  TORCH_CHECK_VALUE(ops::all_finite(geometry_x), "geometry_x contains NaN or Inf");
  ProximityTopology t =
      cloth_topology(n, faces, edges, edge_faces, face_area, vertex_area, edge_area);
  t.aliases = ops::to_aliases(aliases, n, "proximity_pairs");
  check(obstacle_x, "obstacle_x", at::kDouble, -1, 3);
  const int64_t O = obstacle_x.size(0);
  ObstacleTopology ob = obstacle_topology(O, obstacle_faces, obstacle_edges, obstacle_edge_faces);
  TORCH_CHECK_VALUE(ops::all_finite(obstacle_x), "obstacle_x contains NaN or Inf");
  const Tensor oxc = obstacle_x.contiguous();
  ob.x = oxc.data_ptr<double>();
  const Tensor xc = x.contiguous(), gc = geometry_x.contiguous();
  std::vector<ProximityPair> pairs;
  try {
    pairs = proximity_pairs(t, xc.data_ptr<double>(), gc.data_ptr<double>(), O ? &ob : nullptr,
                            self_pairs, repulsion_thickness, absolute, torch_parallel_for(),
                            reuse_trees, continuous);
  } catch (const std::invalid_argument& e) {
    TORCH_CHECK_VALUE(false, "proximity_pairs: ", e.what());
  }
  const int64_t P = static_cast<int64_t>(pairs.size());
  Tensor verts = at::empty({P, 4}, at::kLong), kind = at::empty({P}, at::kLong);
  Tensor area = at::empty({P}, at::kDouble);
  write_pairs(pairs, verts.data_ptr<int64_t>(), kind.data_ptr<int64_t>(), area.data_ptr<double>());
  return {verts, kind, area};
}

// The batched op: B scenes of one mesh (x, geometry_x (B, n, 3), obstacle_x (B, O, 3),
// aliases None or (B, n)), each scene's pairs those of proximity_pairs on it, the scenes in
// parallel on torch's threads (each scene's own tests serial); rows padded to the most pairs
// (P), `count` (B,) each scene's own; each scene's time in g_proximity_seconds.
thread_local std::vector<double> g_proximity_seconds;

std::vector<double> proximity_pairs_batch_last_seconds() { return g_proximity_seconds; }

std::tuple<Tensor, Tensor, Tensor, Tensor> proximity_pairs_batch_op(
    const Tensor& x, const Tensor& geometry_x, const Tensor& faces, const Tensor& edges,
    const Tensor& edge_faces, const Tensor& face_area, const Tensor& vertex_area,
    const Tensor& edge_area, const Tensor& obstacle_x, const Tensor& obstacle_faces,
    const Tensor& obstacle_edges, const Tensor& obstacle_edge_faces, double repulsion_thickness,
    bool self_pairs, bool absolute, bool reuse_trees, bool continuous,
    const std::optional<Tensor>& aliases) {
  const char* op = "proximity_pairs_batch";
  TORCH_CHECK_VALUE(x.defined() && x.device().is_cpu(), op, ": x: expected a CPU tensor");
  TORCH_CHECK_TYPE(x.scalar_type() == at::kDouble, op, ": x: expected dtype Double, got ",
                   x.scalar_type());
  TORCH_CHECK_VALUE(x.dim() == 3 && x.size(0) >= 1 && x.size(2) == 3, op,
                    ": x: expected shape (B, n, 3) with B >= 1, got ", x.sizes());
  const int64_t B = x.size(0), n = x.size(1);
  auto batched = [&](const Tensor& t, const char* name, int64_t rows) {
    TORCH_CHECK_VALUE(t.defined() && t.device().is_cpu(), op, ": ", name,
                      ": expected a CPU tensor");
    TORCH_CHECK_TYPE(t.scalar_type() == at::kDouble, op, ": ", name,
                     ": expected dtype Double, got ", t.scalar_type());
    TORCH_CHECK_VALUE(
        t.dim() == 3 && t.size(0) == B && (rows < 0 || t.size(1) == rows) && t.size(2) == 3, op,
        ": ", name, ": expected shape (", B, ", ",
        rows < 0 ? std::string("*") : std::to_string(rows), ", 3), got ", t.sizes());
    TORCH_CHECK_VALUE(ops::all_finite(t), op, ": ", name, " contains NaN or Inf");
    return t.contiguous();
  };
  const Tensor xc = batched(x, "x", n), gc = batched(geometry_x, "geometry_x", n);
  const Tensor oxc = batched(obstacle_x, "obstacle_x", -1);
  check_repulsion_thickness(repulsion_thickness);
  const ProximityTopology shared =
      cloth_topology(n, faces, edges, edge_faces, face_area, vertex_area, edge_area);
  const int64_t O = oxc.size(1);
  const ObstacleTopology obstacles =
      obstacle_topology(O, obstacle_faces, obstacle_edges, obstacle_edge_faces);
  std::vector<std::vector<int64_t>> scene_aliases(B);
  if (aliases.has_value() && aliases->defined()) {
    const Tensor& a = *aliases;
    TORCH_CHECK_VALUE(a.dim() == 2 && a.size(0) == B && a.size(1) == n, op,
                      ": aliases: expected shape (", B, ", ", n, "), got ", a.sizes());
    for (int64_t b = 0; b < B; ++b) {
      std::vector<int64_t> row = ops::to_aliases(a[b], n, op);
      bool identity = true;
      for (int64_t i = 0; i < n && identity; ++i) identity = row[i] == i;
      if (!identity) scene_aliases[b] = std::move(row);  // identity: no aliases
    }
  }
  const double *xp = xc.data_ptr<double>(), *gp = gc.data_ptr<double>();
  const double* op_x = oxc.data_ptr<double>();
  std::vector<std::vector<ProximityPair>> pairs(B);
  std::vector<std::string> errors(B);
  std::vector<double> seconds(B, 0.0);
  run_tasks(torch_parallel_for(), B, [&](int64_t b) {
    const auto t0 = std::chrono::steady_clock::now();
    try {
      const ProximityTopology* topo = &shared;
      ProximityTopology aliased;
      if (!scene_aliases[b].empty()) {
        aliased = shared;
        aliased.aliases = scene_aliases[b];
        topo = &aliased;
      }
      ObstacleTopology ob = obstacles;
      ob.x = op_x + b * 3 * O;
      pairs[b] =
          proximity_pairs(*topo, xp + b * 3 * n, gp + b * 3 * n, O ? &ob : nullptr, self_pairs,
                          repulsion_thickness, absolute, serial_loop, reuse_trees, continuous);
    } catch (const std::exception& e) {
      errors[b] = e.what();
    }
    seconds[b] = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  });
  int64_t P = 0;
  for (int64_t b = 0; b < B; ++b) {
    TORCH_CHECK_VALUE(errors[b].empty(), op, ": scene ", b, ": ", errors[b]);
    P = std::max<int64_t>(P, static_cast<int64_t>(pairs[b].size()));
  }
  Tensor verts = at::zeros({B, P, 4}, at::kLong), kind = at::zeros({B, P}, at::kLong);
  Tensor area = at::zeros({B, P}, at::kDouble), count = at::empty({B}, at::kLong);
  for (int64_t b = 0; b < B; ++b) {
    write_pairs(pairs[b], verts.data_ptr<int64_t>() + b * 4 * P, kind.data_ptr<int64_t>() + b * P,
                area.data_ptr<double>() + b * P);
    count.data_ptr<int64_t>()[b] = static_cast<int64_t>(pairs[b].size());
  }
  g_proximity_seconds = std::move(seconds);
  return {verts, kind, area, count};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  m.def(
      "proximity_pairs(Tensor x, Tensor geometry_x, Tensor faces, Tensor edges, "
      "Tensor edge_faces, Tensor face_area, Tensor vertex_area, Tensor edge_area, "
      "Tensor obstacle_x, Tensor obstacle_faces, Tensor obstacle_edges, "
      "Tensor obstacle_edge_faces, float repulsion_thickness, bool self_pairs, bool absolute, "
      "bool reuse_trees=True, bool continuous=False, Tensor? aliases=None) -> (Tensor verts, "
      "Tensor kind, Tensor area)");
  m.def(
      "proximity_pairs_batch(Tensor x, Tensor geometry_x, Tensor faces, Tensor edges, "
      "Tensor edge_faces, Tensor face_area, Tensor vertex_area, Tensor edge_area, "
      "Tensor obstacle_x, Tensor obstacle_faces, Tensor obstacle_edges, "
      "Tensor obstacle_edge_faces, float repulsion_thickness, bool self_pairs, bool absolute, "
      "bool reuse_trees=True, bool continuous=False, Tensor? aliases=None) -> (Tensor verts, "
      "Tensor kind, Tensor area, Tensor count)");
  m.def("proximity_pairs_batch_last_seconds() -> float[]");
}

TORCH_LIBRARY_IMPL(diffcloth, CPU, m) {
  m.impl("proximity_pairs", &proximity_pairs_op);
  m.impl("proximity_pairs_batch", &proximity_pairs_batch_op);
}

TORCH_LIBRARY_IMPL(diffcloth, CompositeExplicitAutograd, m) {
  m.impl("proximity_pairs_batch_last_seconds", &proximity_pairs_batch_last_seconds);
}

}  // namespace diffcloth
