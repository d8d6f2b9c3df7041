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

  // A part of a query's traversal: the pairs within subtree `a` (within, of a self query),
  // or between subtree `a` of the first tree and subtree `b` of the second (of the tree
  // itself in a self query).
  struct Part {
    int a, b;
    bool within;
  };
  // The traversal of a.self_pairs() (same, b ignored) or of pairs(a, b), cut into parts by
  // expanding it level by level until there are at least `parts` or nothing left to expand,
  // in an order fixed by the trees: running every part (run_part) reports every pair of the
  // query once. For running the parts in parallel.
  template <bool Marked = false>
  static std::vector<Part> split(const BVH& a, const BVH& b, bool same, size_t parts) {
    const BVH& bb = same ? a : b;
    std::vector<Part> cur, next;
    if (same && !a.nodes_.empty()) cur.push_back({0, 0, true});
    if (!same && !a.nodes_.empty() && !b.nodes_.empty()) cur.push_back({0, 0, false});
    bool grew = true;
    while (grew && cur.size() < parts) {
      grew = false;
      next.clear();
      for (const Part& p : cur) {
        const Node& A = a.nodes_[p.a];
        if (p.within) {
          grew = true;  // a leaf has no pairs; an internal node gives three parts
          if (A.leaf >= 0 || (Marked && !A.marked)) continue;
          next.push_back({p.a + 1, p.a + 1, true});
          next.push_back({A.right, A.right, true});
          next.push_back({p.a + 1, A.right, false});
          continue;
        }
        const Node& B = bb.nodes_[p.b];
        if ((Marked && !A.marked && !B.marked) || !A.overlaps(B)) {
          grew = true;
          continue;
        }
        if (A.leaf >= 0 && B.leaf >= 0) {
          next.push_back(p);
          continue;
        }
        grew = true;
        if (B.leaf >= 0 || (A.leaf < 0 && A.diag2 >= B.diag2)) {  // as cross() descends
          next.push_back({p.a + 1, p.b, false});
          next.push_back({A.right, p.b, false});
        } else {
          next.push_back({p.a, p.b + 1, false});
          next.push_back({p.a, B.right, false});
        }
      }
      cur.swap(next);
    }
    return cur;
  }
  // Reports the pairs of one part of split(a, b, same, ...) to callback(int, int).
  template <bool Marked = false, typename F>
  static void run_part(const BVH& a, const BVH& b, bool same, const Part& part, F&& callback) {
    if (part.within)
      a.self_node<Marked>(part.a, callback);
    else if (same)
      cross<true, Marked>(a, part.a, a, part.b, callback);
    else
      cross<false, Marked>(a, part.a, b, part.b, callback);
  }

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
