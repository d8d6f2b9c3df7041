// Torch op of the static intersection check (namespace diffcloth; helpers in collision_ops.h).
//
//  intersections(x, faces, edges, obstacle_x, obstacle_faces, aliases=None) -> (edge, face, kind)
//      x (n, 3) cloth positions, faces (F, 3), edges (E, 2); obstacle_x (m, 3) and
//      obstacle_faces (Fo, 3), possibly empty ((0, 3)); aliases None or (n,) int64, each cloth
//      vertex's representative (the collision aliases of a seam, core/aliases.h: an edge and a
//      face sharing one touch at it and are not tested). Every edge that properly crosses a
//      triangle (core/collision/intersections.h: predicate and tolerance), as three (I,) int64
//      tensors sorted by kind, edge, face: kind 0 cloth edge / cloth face (pairs sharing a
//      vertex skipped), 1 cloth edge / obstacle face, 2 obstacle edge / cloth face. The edge of
//      kind 2 is a row of the obstacle's unique edges (min, max) in lexicographic order
//      (diffcloth.collision.mesh_edges(obstacle_faces)). Not differentiable.
#include <torch/library.h>

#include "core/collision/intersections.h"
#include "ops/collision_ops.h"

namespace diffcloth::ops {

using namespace diffcloth::collision;
using at::Tensor;

namespace {

std::tuple<Tensor, Tensor, Tensor> intersections(const Tensor& x, const Tensor& faces,
                                                 const Tensor& edges, const Tensor& obstacle_x,
                                                 const Tensor& obstacle_faces,
                                                 const std::optional<Tensor>& aliases) {
  const Positions X = to_positions(x, "x");
  const Positions OX = to_positions(obstacle_x, "obstacle_x");
  const Faces F = to_indices<3>(faces, "faces");
  const Edges E = to_indices<2>(edges, "edges");
  const Faces OF = to_indices<3>(obstacle_faces, "obstacle_faces");
  const std::vector<int64_t> A = to_aliases(aliases, X.rows(), "intersections");
  std::vector<Intersection> found;
  try {
    found = find_intersections(X, F, E, OX, OF, kIntersectionTolerance, A);
  } catch (const std::invalid_argument& e) {
    TORCH_CHECK_VALUE(false, "intersections: ", e.what());
  }
  const long I = long(found.size());
  auto L = at::dtype(at::kLong);
  Tensor edge = at::empty({I}, L), face = at::empty({I}, L), kind = at::empty({I}, L);
  int64_t *pe = edge.data_ptr<int64_t>(), *pf = face.data_ptr<int64_t>();
  int64_t* pk = kind.data_ptr<int64_t>();
  for (long i = 0; i < I; ++i) {
    pe[i] = found[i].edge;
    pf[i] = found[i].face;
    pk[i] = int64_t(found[i].kind);
  }
  return {edge, face, kind};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  m.def(
      "intersections(Tensor x, Tensor faces, Tensor edges, Tensor obstacle_x, Tensor "
      "obstacle_faces, Tensor? aliases=None) -> (Tensor edge, Tensor face, Tensor kind)",
      cpu_kernel(&intersections));
}

}  // namespace diffcloth::ops
