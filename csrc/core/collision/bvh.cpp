#include "core/collision/bvh.h"

#include <stdexcept>
#include <string>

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
  nodes_.reserve(2 * leaves.size() - 1);
  items_.resize(leaves.size());
  keys_.resize(3 * leaves.size());
  for (size_t i = 0; i < leaves.size(); ++i) {
    items_[i] = int(i);
    for (int d = 0; d < 3; ++d) keys_[3 * i + d] = leaves[i].lo[d] + leaves[i].hi[d];
  }
  build_range(0, int(leaves.size()));
  refit_boxes(leaves);
}

int BVH::build_range(int begin, int end) {
  const int id = int(nodes_.size());
  nodes_.emplace_back();
  if (end - begin == 1) {
    nodes_[id].leaf = items_[begin];
    return id;
  }
  // The split of a median on the longest axis of the leaf box centres.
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
  return id;
}

void BVH::refit_boxes(const std::vector<AABB>& leaves) {
  // Children follow their parent: bottom-up is the reverse order.
  for (int id = int(nodes_.size()) - 1; id >= 0; --id) {
    Node& nd = nodes_[id];
    if (nd.leaf >= 0)
      set_leaf_box(nd, leaves[nd.leaf]);
    else
      set_union_box(id);
  }
}

void BVH::refit(const std::vector<AABB>& leaves) {
  if (leaves.size() != leaf_count_)
    throw std::invalid_argument("BVH::refit: expected as many leaves as at build time");
  refit_boxes(leaves);
}

void BVH::mark(const std::vector<char>& leaf_marked) {
  if (!leaf_marked.empty() && leaf_marked.size() != leaf_count_)
    throw std::invalid_argument("BVH::mark: expected " + std::to_string(leaf_count_) +
                                " flags, got " + std::to_string(leaf_marked.size()));
  // Preorder: children follow their parent, so a reverse sweep sees them first.
  for (int i = int(nodes_.size()) - 1; i >= 0; --i) {
    Node& nd = nodes_[i];
    if (nd.leaf >= 0)
      nd.marked = !leaf_marked.empty() && leaf_marked[nd.leaf];
    else
      nd.marked = nodes_[i + 1].marked || nodes_[nd.right].marked;
  }
}

}  // namespace diffcloth::collision
