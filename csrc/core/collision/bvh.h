// Axis-aligned bounding box tree over swept primitives: leaves are boxes of a primitive's
// positions at the start and end of the step, inflated by the collision thickness.
// Build once (median split on the longest axis), refit when the end positions change.
//
// Nodes are stored in preorder (a node's left child follows it, a subtree is a contiguous
// range). The order in which the queries report pairs depends on the tree.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <vector>

namespace diffcloth::collision {

struct AABB {
  Eigen::Vector3d lo = Eigen::Vector3d::Constant(1e300);
  Eigen::Vector3d hi = Eigen::Vector3d::Constant(-1e300);
  void expand(const Eigen::Vector3d& p) {
    lo = lo.cwiseMin(p);
    hi = hi.cwiseMax(p);
  }
  void expand(const AABB& b) {
    lo = lo.cwiseMin(b.lo);
    hi = hi.cwiseMax(b.hi);
  }
  void inflate(double d) {
    lo.array() -= d;
    hi.array() += d;
  }
  bool overlaps(const AABB& b) const {
    return (lo.array() <= b.hi.array()).all() && (b.lo.array() <= hi.array()).all();
  }
};

class BVH {
 public:
  void build(const std::vector<AABB>& leaves);
  // Same leaf count and order as at build time (std::invalid_argument otherwise).
  void refit(const std::vector<AABB>& leaves);
  bool empty() const { return nodes_.empty(); }
  size_t leaf_count() const { return leaf_count_; }

  // Every pair i < j of overlapping leaves of this tree; callback(int, int). Marked: only the
  // pairs with a marked leaf (see mark).
  template <bool Marked = false, typename F>
  void self_pairs(F&& callback) const {
    if (!nodes_.empty()) self_node<Marked>(0, callback);
  }
  // Every pair (leaf of a, leaf of b) with overlapping boxes; callback(int, int). Marked: only
  // the pairs with a marked leaf in a or in b.
  template <bool Marked = false, typename F>
  static void pairs(const BVH& a, const BVH& b, F&& callback) {
    if (!a.nodes_.empty() && !b.nodes_.empty()) cross<false, Marked>(a, 0, b, 0, callback);
  }
  // Marks the leaves with leaf_marked[primitive] != 0 (size: the leaf count) and the nodes
  // above them, for the Marked queries; an empty vector unmarks everything.
  void mark(const std::vector<char>& leaf_marked);

 private:
  struct Node {
    double lo[3], hi[3];
    double diag2;         // squared diagonal of the box
    int right = -1;       // right child (the left one is the next node), -1 for a leaf
    int leaf = -1;        // primitive index of a leaf
    bool marked = false;  // the subtree holds a marked leaf
    bool overlaps(const Node& b) const {
      return lo[0] <= b.hi[0] && lo[1] <= b.hi[1] && lo[2] <= b.hi[2] && b.lo[0] <= hi[0] &&
             b.lo[1] <= hi[1] && b.lo[2] <= hi[2];
    }
  };
  int build_range(int begin, int end);
  void refit_boxes(const std::vector<AABB>& leaves);
  void set_leaf_box(Node& nd, const AABB& box);
  void set_union_box(int node);

  template <bool Marked, typename F>
  void self_node(int node, F& callback) const {
    const Node& nd = nodes_[node];
    if (nd.leaf >= 0 || (Marked && !nd.marked)) return;
    self_node<Marked>(node + 1, callback);
    self_node<Marked>(nd.right, callback);
    cross<true, Marked>(*this, node + 1, *this, nd.right, callback);
  }

  template <bool Same, bool Marked, typename F>
  static void cross(const BVH& a, int na, const BVH& b, int nb, F& callback) {
    const Node& A = a.nodes_[na];
    const Node& B = b.nodes_[nb];
    if (Marked && !A.marked && !B.marked) return;
    if (!A.overlaps(B)) return;
    if (A.leaf >= 0 && B.leaf >= 0) {
      if (Same)
        callback(std::min(A.leaf, B.leaf), std::max(A.leaf, B.leaf));
      else
        callback(A.leaf, B.leaf);
      return;
    }
    // Descend the larger (or the only internal) node.
    const bool split_a = B.leaf >= 0 || (A.leaf < 0 && A.diag2 >= B.diag2);
    if (split_a) {
      cross<Same, Marked>(a, na + 1, b, nb, callback);
      cross<Same, Marked>(a, A.right, b, nb, callback);
    } else {
      cross<Same, Marked>(a, na, b, nb + 1, callback);
      cross<Same, Marked>(a, na, b, B.right, callback);
    }
  }

  std::vector<Node> nodes_;
  size_t leaf_count_ = 0;
  // Build scratch: primitive order and split keys (lo + hi of each leaf box, per axis).
  std::vector<int> items_;
  std::vector<double> keys_;
};

}  // namespace diffcloth::collision
