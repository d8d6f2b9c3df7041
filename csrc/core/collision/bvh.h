// Axis-aligned bounding box tree over swept primitives: leaves are boxes of a primitive's
// positions at the start and end of the step, inflated by the collision thickness.
// Build once (median split on the longest axis), refit when the end positions change.
#pragma once

#include <Eigen/Core>

#include <functional>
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
  using PairCallback = std::function<void(int, int)>;

  void build(const std::vector<AABB>& leaves);
  // Same leaf count and order as at build time.
  void refit(const std::vector<AABB>& leaves);
  bool empty() const { return nodes_.empty(); }

  // Every pair i < j of overlapping leaves of this tree.
  void self_pairs(const PairCallback& callback) const;
  // Every pair (leaf of a, leaf of b) with overlapping boxes.
  static void pairs(const BVH& a, const BVH& b, const PairCallback& callback);

 private:
  struct Node {
    AABB box;
    int left = -1, right = -1;  // children, -1 for a leaf
    int leaf = -1;              // primitive index of a leaf
  };
  int build_range(std::vector<int>& items, int begin, int end, const std::vector<AABB>& leaves);
  void refit_node(int node, const std::vector<AABB>& leaves);
  void self_node(int node, const PairCallback& callback) const;
  static void cross(const BVH& a, int na, const BVH& b, int nb, bool same,
                    const PairCallback& callback);
  std::vector<Node> nodes_;
};

}  // namespace diffcloth::collision
