#include "core/collision/bvh.h"

#include <algorithm>
#include <stdexcept>

namespace diffcloth::collision {

void BVH::build(const std::vector<AABB>& leaves) {
  nodes_.clear();
  if (leaves.empty()) return;
  nodes_.reserve(2 * leaves.size());
  std::vector<int> items(leaves.size());
  for (size_t i = 0; i < items.size(); ++i) items[i] = int(i);
  build_range(items, 0, int(items.size()), leaves);
}

int BVH::build_range(std::vector<int>& items, int begin, int end,
                     const std::vector<AABB>& leaves) {
  const int id = int(nodes_.size());
  nodes_.emplace_back();
  if (end - begin == 1) {
    nodes_[id].leaf = items[begin];
    nodes_[id].box = leaves[items[begin]];
    return id;
  }
  AABB centers;
  for (int i = begin; i < end; ++i)
    centers.expand(0.5 * (leaves[items[i]].lo + leaves[items[i]].hi));
  int axis;
  (centers.hi - centers.lo).maxCoeff(&axis);
  const int mid = (begin + end) / 2;
  std::nth_element(items.begin() + begin, items.begin() + mid, items.begin() + end,
                   [&](int a, int b) {
                     return leaves[a].lo[axis] + leaves[a].hi[axis] <
                            leaves[b].lo[axis] + leaves[b].hi[axis];
                   });
  const int left = build_range(items, begin, mid, leaves);
  const int right = build_range(items, mid, end, leaves);
  nodes_[id].left = left;
  nodes_[id].right = right;
  nodes_[id].box = nodes_[left].box;
  nodes_[id].box.expand(nodes_[right].box);
  return id;
}

void BVH::refit(const std::vector<AABB>& leaves) {
  if (nodes_.empty()) return;
  refit_node(0, leaves);
}

void BVH::refit_node(int node, const std::vector<AABB>& leaves) {
  Node& nd = nodes_[node];
  if (nd.leaf >= 0) {
    if (nd.leaf >= int(leaves.size()))
      throw std::invalid_argument("BVH::refit: fewer leaves than at build time");
    nd.box = leaves[nd.leaf];
    return;
  }
  refit_node(nd.left, leaves);
  refit_node(nd.right, leaves);
  nodes_[node].box = nodes_[nodes_[node].left].box;
  nodes_[node].box.expand(nodes_[nodes_[node].right].box);
}

void BVH::self_pairs(const PairCallback& callback) const {
  if (!nodes_.empty()) self_node(0, callback);
}

void BVH::self_node(int node, const PairCallback& callback) const {
  const Node& nd = nodes_[node];
  if (nd.leaf >= 0) return;
  self_node(nd.left, callback);
  self_node(nd.right, callback);
  cross(*this, nd.left, *this, nd.right, true, callback);
}

void BVH::pairs(const BVH& a, const BVH& b, const PairCallback& callback) {
  if (!a.nodes_.empty() && !b.nodes_.empty()) cross(a, 0, b, 0, false, callback);
}

void BVH::cross(const BVH& a, int na, const BVH& b, int nb, bool same,
                const PairCallback& callback) {
  const Node& A = a.nodes_[na];
  const Node& B = b.nodes_[nb];
  if (!A.box.overlaps(B.box)) return;
  if (A.leaf >= 0 && B.leaf >= 0) {
    if (same)
      callback(std::min(A.leaf, B.leaf), std::max(A.leaf, B.leaf));
    else
      callback(A.leaf, B.leaf);
    return;
  }
  // Descend the larger (or the only internal) node.
  const bool split_a =
      B.leaf >= 0 || (A.leaf < 0 && (A.box.hi - A.box.lo).squaredNorm() >=
                                        (B.box.hi - B.box.lo).squaredNorm());
  if (split_a) {
    cross(a, A.left, b, nb, same, callback);
    cross(a, A.right, b, nb, same, callback);
  } else {
    cross(a, na, b, B.left, same, callback);
    cross(a, na, b, B.right, same, callback);
  }
}

}  // namespace diffcloth::collision
