#include "core/collision/mesh_trees.h"

#include <algorithm>

namespace diffcloth::collision {

namespace {

// Boxes of primitives of K vertices (idx: K per primitive, null for the vertices themselves)
// over positions x0 and x1, inflated by pad.
template <int K>
void boxes_of(const double* x0, const double* x1, const int64_t* idx, int64_t count, double pad,
              std::vector<AABB>& boxes) {
  boxes.assign(count, AABB());
  for (int64_t i = 0; i < count; ++i) {
    for (int k = 0; k < K; ++k) {
      const int64_t v = idx ? idx[K * i + k] : i;
      boxes[i].expand(Eigen::Vector3d::Map(x0 + 3 * v));
      boxes[i].expand(Eigen::Vector3d::Map(x1 + 3 * v));
    }
    boxes[i].inflate(pad);
  }
}

template <class T>
bool same_as(const std::vector<T>& kept, const T* p, int64_t count) {
  return int64_t(kept.size()) == count && std::equal(kept.begin(), kept.end(), p);
}

}  // namespace

TreeFit MeshTrees::fit(const double* x0, const double* x1, int64_t nv, const int64_t* faces,
                       int64_t nf, const int64_t* edges, int64_t ne, double pad, int max_refits,
                       bool reuse) {
  const bool same_mesh = reuse && !vtree_.empty() && pad == pad_ &&
                         same_as(faces_, faces, 3 * nf) && same_as(edges_, edges, 2 * ne) &&
                         int64_t(x0_.size()) == 3 * nv;
  if (same_mesh && same_as(x0_, x0, 3 * nv) && same_as(x1_, x1, 3 * nv)) return TreeFit::Kept;
  boxes_of<1>(x0, x1, nullptr, nv, pad, vbox_);
  boxes_of<3>(x0, x1, faces, nf, pad, fbox_);
  boxes_of<2>(x0, x1, edges, ne, pad, ebox_);
  x0_.assign(x0, x0 + 3 * nv);
  x1_.assign(x1, x1 + 3 * nv);
  if (same_mesh && (max_refits <= 0 || refits_ < max_refits)) {
    vtree_.refit(vbox_);
    ftree_.refit(fbox_);
    etree_.refit(ebox_);
    ++refits_;
    return TreeFit::Refitted;
  }
  vtree_.build(vbox_);
  ftree_.build(fbox_);
  etree_.build(ebox_);
  faces_.assign(faces, faces + 3 * nf);
  edges_.assign(edges, edges + 2 * ne);
  pad_ = pad;
  refits_ = 0;
  return TreeFit::Built;
}

}  // namespace diffcloth::collision
