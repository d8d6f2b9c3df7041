#include "core/collision/bvh.h"

#include <stdexcept>

namespace diffcloth::collision {

void BVH::set_leaf_box(Node& nd, const AABB& box) {
  for (int d = 0; d < 3; ++d) nd.lo[d] = box.lo[d], nd.hi[d] = box.hi[d];
  nd.diag2 = (box.hi - box.lo).squaredNorm();
}

void BVH::set_union_box(int node) {
  Node& nd = nodes_[node];
  const Node& l = nodes_[node + 1];
  const Node& r = nodes_[nd.right];
  AABB box;
  for (int d = 0; d < 3; ++d) {
    box.lo[d] = std::min(l.lo[d], r.lo[d]);
    box.hi[d] = std::max(l.hi[d], r.hi[d]);
  }
  set_leaf_box(nd, box);
}

void BVH::build(const std::vector<AABB>& leaves) {
  nodes_.clear();
  leaf_count_ = leaves.size();
  if (leaves.empty()) return;
  nodes_.reserve(2 * leaves.size());
  items_.resize(leaves.size());
  keys_.resize(3 * leaves.size());
  for (size_t i = 0; i < leaves.size(); ++i) {
    items_[i] = int(i);
    for (int d = 0; d < 3; ++d) keys_[3 * i + d] = leaves[i].lo[d] + leaves[i].hi[d];
  }
  build_range(0, int(leaves.size()));
  // Leaf boxes, then the internal ones bottom-up (children follow their parent).
  for (Node& nd : nodes_)
    if (nd.leaf >= 0) set_leaf_box(nd, leaves[nd.leaf]);
  for (int id = int(nodes_.size()) - 1; id >= 0; --id)
    if (nodes_[id].leaf < 0) set_union_box(id);
}

int BVH::build_range(int begin, int end) {
  const int id = int(nodes_.size());
  nodes_.emplace_back();
  if (end - begin == 1) {
    nodes_[id].leaf = items_[begin];
    return id;
  }
  Eigen::Vector3d clo = Eigen::Vector3d::Constant(1e300), chi = Eigen::Vector3d::Constant(-1e300);
  for (int i = begin; i < end; ++i) {
    const Eigen::Vector3d c = 0.5 * Eigen::Vector3d::Map(&keys_[3 * size_t(items_[i])]);
    clo = clo.cwiseMin(c);
    chi = chi.cwiseMax(c);
  }
  int axis;
  (chi - clo).maxCoeff(&axis);
  const int mid = (begin + end) / 2;
  const double* keys = keys_.data();
  std::nth_element(items_.begin() + begin, items_.begin() + mid, items_.begin() + end,
                   [keys, axis](int a, int b) { return keys[3 * a + axis] < keys[3 * b + axis]; });
  build_range(begin, mid);
  const int right = build_range(mid, end);
  nodes_[id].right = right;
  nodes_[id].axis = axis;
  return id;
}

bool BVH::refit_all(const std::vector<AABB>& leaves, bool verify) {
  if (verify) {
    clo_.resize(nodes_.size());
    chi_.resize(nodes_.size());
  }
  for (int id = int(nodes_.size()) - 1; id >= 0; --id) {
    Node& nd = nodes_[id];
    if (nd.leaf >= 0) {
      if (nd.leaf >= int(leaves.size()))
        throw std::invalid_argument("BVH::refit: fewer leaves than at build time");
      set_leaf_box(nd, leaves[nd.leaf]);
      if (verify) clo_[id] = chi_[id] = 0.5 * (leaves[nd.leaf].lo + leaves[nd.leaf].hi);
      continue;
    }
    set_union_box(id);
    if (!verify) continue;
    const int l = id + 1, r = nd.right;
    clo_[id] = clo_[l].cwiseMin(clo_[r]);
    chi_[id] = chi_[l].cwiseMax(chi_[r]);
    int axis;
    (chi_[id] - clo_[id]).maxCoeff(&axis);
    // The split a build makes here: the lower half of the centres along `axis`; the same
    // halves as this node's children when they are apart along it.
    if (axis != nd.axis || !(chi_[l][axis] < clo_[r][axis])) return false;
  }
  return true;
}

void BVH::refit(const std::vector<AABB>& leaves) {
  if (nodes_.empty()) return;
  refit_all(leaves, false);
}

void BVH::update(const std::vector<AABB>& leaves) {
  if (!nodes_.empty() && leaf_count_ == leaves.size() && refit_all(leaves, true)) return;
  build(leaves);
}

}  // namespace diffcloth::collision
