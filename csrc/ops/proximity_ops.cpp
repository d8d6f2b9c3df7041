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
#include <torch/library.h>
#include <torch/torch.h>

#include <cmath>
#include <stdexcept>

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
  check(faces, "faces", at::kLong, -1, 3);
  check(edges, "edges", at::kLong, -1, 2);
  const int64_t F = faces.size(0), E = edges.size(0);
  check(edge_faces, "edge_faces", at::kLong, E, 2);
  check(face_area, "face_area", at::kDouble, F, -1);
  check(vertex_area, "vertex_area", at::kDouble, n, -1);
  check(edge_area, "edge_area", at::kDouble, E, -1);
  TORCH_CHECK_VALUE(std::isfinite(repulsion_thickness) && repulsion_thickness > 0,
                    "repulsion_thickness: expected a positive finite value, got ",
                    repulsion_thickness);
  TORCH_CHECK_VALUE(at::isfinite(x).all().item<bool>(), "x contains NaN or Inf");
  TORCH_CHECK_VALUE(at::isfinite(geometry_x).all().item<bool>(), "geometry_x contains NaN or Inf");
  ProximityTopology t;
  t.num_vertices = n;
  t.faces = copy<int64_t>(faces);
  t.edges = copy<int64_t>(edges);
  t.edge_faces = copy<int64_t>(edge_faces);
  t.face_area = copy<double>(face_area);
  t.vertex_area = copy<double>(vertex_area);
  t.edge_area = copy<double>(edge_area);
  t.aliases = ops::to_aliases(aliases, n, "proximity_pairs");
  for (int64_t v : t.faces)
    TORCH_CHECK_VALUE(v >= 0 && v < n, "faces: vertex index ", v, " out of range [0, ", n, ")");
  for (int64_t v : t.edges)
    TORCH_CHECK_VALUE(v >= 0 && v < n, "edges: vertex index ", v, " out of range [0, ", n, ")");
  for (int64_t f : t.edge_faces)
    TORCH_CHECK_VALUE(f >= -1 && f < F, "edge_faces: face index ", f, " out of range [-1, ", F,
                      ")");
  check(obstacle_x, "obstacle_x", at::kDouble, -1, 3);
  const int64_t O = obstacle_x.size(0);
  check(obstacle_faces, "obstacle_faces", at::kLong, -1, 3);
  check(obstacle_edges, "obstacle_edges", at::kLong, -1, 2);
  check(obstacle_edge_faces, "obstacle_edge_faces", at::kLong, obstacle_edges.size(0), 2);
  TORCH_CHECK_VALUE(at::isfinite(obstacle_x).all().item<bool>(), "obstacle_x contains NaN or Inf");
  const Tensor oxc = obstacle_x.contiguous();
  ObstacleTopology ob;
  ob.num_vertices = O;
  ob.x = oxc.data_ptr<double>();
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
  int64_t* vp = verts.data_ptr<int64_t>();
  int64_t* kp = kind.data_ptr<int64_t>();
  double* ap = area.data_ptr<double>();
  for (int64_t c = 0; c < P; ++c) {
    for (int k = 0; k < 4; ++k) vp[4 * c + k] = pairs[c].verts[k];
    kp[c] = static_cast<int64_t>(pairs[c].kind);
    ap[c] = pairs[c].area;
  }
  return {verts, kind, area};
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
}

TORCH_LIBRARY_IMPL(diffcloth, CPU, m) { m.impl("proximity_pairs", &proximity_pairs_op); }

}  // namespace diffcloth
