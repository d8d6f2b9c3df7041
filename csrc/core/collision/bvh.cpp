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
  nodes_.reserve(2 * leaves.size() - 1);
  items_.resize(leaves.size());
  keys_.resize(3 * leaves.size());
  for (size_t i = 0; i < leaves.size(); ++i) {
    items_[i] = int(i);
    for (int d = 0; d < 3; ++d) keys_[3 * i + d] = leaves[i].lo[d] + leaves[i].hi[d];
  }
  build_range(0, int(leaves.size()));
  leaf_node_.assign(leaves.size(), -1);
  for (size_t id = 0; id < nodes_.size(); ++id)
    if (nodes_[id].leaf >= 0) leaf_node_[nodes_[id].leaf] = int(id);
  refit_boxes(leaves);
}

int BVH::build_range(int begin, int end) {
  const int id = int(nodes_.size());
  nodes_.emplace_back();
  nodes_[id].count = end - begin;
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
  if (nodes_.empty()) return;
  if (leaves.size() < leaf_count_)
    throw std::invalid_argument("BVH::refit: fewer leaves than at build time");
  refit_boxes(leaves);
}

bool BVH::cross_before(const BVH& a, int na, const BVH& b, int nb, int a1, int b1, int a2,
                       int b2) {
  // Follow the recursion of `cross` down to where the two pairs part.
  for (;;) {
    const Node& A = a.nodes_[na];
    const Node& B = b.nodes_[nb];
    if (A.leaf >= 0 && B.leaf >= 0) return false;  // the same pair
    const bool split_a = B.leaf >= 0 || (A.leaf < 0 && A.diag2 >= B.diag2);
    if (split_a) {
      const int c1 = a.child_towards(na, a1), c2 = a.child_towards(na, a2);
      if (c1 != c2) return c1 == na + 1;
      na = c1;
    } else {
      const int c1 = b.child_towards(nb, b1), c2 = b.child_towards(nb, b2);
      if (c1 != c2) return c1 == nb + 1;
      nb = c1;
    }
  }
}

bool BVH::pair_before(const BVH& a, const BVH& b, int a1, int b1, int a2, int b2) {
  return cross_before(a, 0, b, 0, a1, b1, a2, b2);
}

bool BVH::self_pair_before(int i1, int j1, int i2, int j2) const {
  // self_node(n): the pairs under the left child, those under the right one, then those
  // across (left leaf first).
  int node = 0;
  for (;;) {
    const int l = node + 1;
    auto part = [&](int i, int j) {
      const bool li = contains(l, i), lj = contains(l, j);
      return li && lj ? 0 : (!li && !lj ? 1 : 2);
    };
    const int p1 = part(i1, j1), p2 = part(i2, j2);
    if (p1 != p2) return p1 < p2;
    if (p1 == 2) {
      const int r = nodes_[node].right;
      const bool i1l = contains(l, i1), i2l = contains(l, i2);
      return cross_before(*this, l, *this, r, i1l ? i1 : j1, i1l ? j1 : i1, i2l ? i2 : j2,
                          i2l ? j2 : i2);
    }
    node = p1 == 0 ? l : nodes_[node].right;
  }
}

}  // namespace diffcloth::collision
