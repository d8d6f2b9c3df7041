#include "core/collision/detection.h"

#include <algorithm>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>

namespace diffcloth::collision {

namespace {

void check_indices(
    const Eigen::Ref<const Eigen::Matrix<long, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>>&
        idx,
    long n, const char* name) {
  if (idx.size() == 0) return;
  if (idx.minCoeff() < 0 || idx.maxCoeff() >= n)
    throw std::invalid_argument(std::string(name) + ": expected vertex indices in [0, " +
                                std::to_string(n) + "), got range [" +
                                std::to_string(idx.minCoeff()) + ", " +
                                std::to_string(idx.maxCoeff()) + "]");
}

template <int K, typename Idx>
std::vector<AABB> swept_boxes(const Positions& s, const Positions& e, const Idx& idx, double pad) {
  std::vector<AABB> boxes(idx.rows());
  for (long i = 0; i < idx.rows(); ++i) {
    for (int k = 0; k < K; ++k) {
      boxes[i].expand(Vec3(s.row(idx(i, k))));
      boxes[i].expand(Vec3(e.row(idx(i, k))));
    }
    boxes[i].inflate(pad);
  }
  return boxes;
}

std::vector<AABB> vertex_boxes(const Positions& s, const Positions& e, double pad) {
  std::vector<AABB> boxes(s.rows());
  for (long i = 0; i < s.rows(); ++i) {
    boxes[i].expand(Vec3(s.row(i)));
    boxes[i].expand(Vec3(e.row(i)));
    boxes[i].inflate(pad);
  }
  return boxes;
}

struct KeptTrees {
  CollisionDetector::Trees trees;
  bool leased = false;
};

thread_local KeptTrees kept;

// Trees of the broad phase are rebuilt after this many detectors of refits.
constexpr int kMaxTreeAge = 64;

// Refit a kept tree to new boxes, or build it when the primitive count differs.
void fit(BVH& tree, const std::vector<AABB>& boxes) {
  if (tree.empty() || tree.leaf_count() != boxes.size())
    tree.build(boxes);
  else
    tree.refit(boxes);
}

}  // namespace

CollisionDetector::TreeLease::TreeLease() {
  if (kept.leased) return;
  trees = std::move(kept.trees);
  kept.leased = leased_ = true;
}

CollisionDetector::TreeLease::~TreeLease() {
  if (!leased_) return;
  kept.trees = std::move(trees);
  kept.leased = false;
}

CollisionDetector::CollisionDetector(const SurfaceMesh& cloth, const SurfaceMesh& obstacle,
                                     bool self_collision, double thickness,
                                     bool arcsim_narrow_phase)
    : cloth_(cloth),
      obstacle_(obstacle),
      self_(self_collision),
      thickness_(thickness),
      arcsim_(arcsim_narrow_phase),
      n_(cloth.start.rows()),
      trees_(lease_.trees) {
  check_indices(cloth.faces, n_, "faces");
  check_indices(cloth.edges, n_, "edges");
  check_indices(obstacle.faces, obstacle.start.rows(), "obs_faces");
  check_indices(obstacle.edges, obstacle.start.rows(), "obs_edges");
  if (obstacle.end.rows() != obstacle.start.rows())
    throw std::invalid_argument("obs_end: expected as many rows as obs_start");
  const double pad = 0.5 * thickness + 1e-12;
  obs_vbox_ = vertex_boxes(obstacle.start, obstacle.end, pad);
  obs_fbox_ = swept_boxes<3>(obstacle.start, obstacle.end, obstacle.faces, pad);
  obs_ebox_ = swept_boxes<2>(obstacle.start, obstacle.end, obstacle.edges, pad);
  if (++trees_.age > kMaxTreeAge) trees_ = Trees();
  fit(trees_.obs_vtree, obs_vbox_);
  fit(trees_.obs_ftree, obs_fbox_);
  fit(trees_.obs_etree, obs_ebox_);
}

void CollisionDetector::cloth_boxes(const Positions& end) {
  const double pad = 0.5 * thickness_ + 1e-12;
  vbox_ = vertex_boxes(cloth_.start, end, pad);
  fbox_ = swept_boxes<3>(cloth_.start, end, cloth_.faces, pad);
  ebox_ = swept_boxes<2>(cloth_.start, end, cloth_.edges, pad);
  fit(trees_.vtree, vbox_);
  fit(trees_.ftree, fbox_);
  fit(trees_.etree, ebox_);
}

std::vector<Impact> CollisionDetector::detect(const Positions& cloth_end, int iteration) {
  if (cloth_end.rows() != n_)
    throw std::invalid_argument("detect: expected " + std::to_string(n_) + " end positions");
  cloth_boxes(cloth_end);
  auto start_of = [&](long g) -> Vec3 {
    return g < n_ ? Vec3(cloth_.start.row(g)) : Vec3(obstacle_.start.row(g - n_));
  };
  auto end_of = [&](long g) -> Vec3 {
    return g < n_ ? Vec3(cloth_end.row(g)) : Vec3(obstacle_.end.row(g - n_));
  };
  const bool incremental =
      iteration > 0 && iteration == last_iteration_ + 1 && last_end_.rows() == n_;
  std::vector<char> moved;
  if (incremental) {
    moved.assign(n_, 0);
    for (long i = 0; i < n_; ++i) moved[i] = cloth_end.row(i) != last_end_.row(i);
  }
  auto unmoved = [&](const std::array<long, 4>& v) {
    for (long g : v)
      if (g < n_ && moved[g]) return false;
    return true;
  };
  std::vector<Found> found;
  if (incremental)
    for (const Found& f : last_found_)
      if (unmoved(f.impact.verts)) {
        found.push_back(f);
        found.back().impact.iteration = iteration;
      }
  int query = 0;
  auto test = [&](PairKind kind, const std::array<long, 4>& v, int a, int b) {
    if (incremental && unmoved(v)) return;  // carried over above, or clean as before
    std::array<Vec3, 4> xs, xe, xe_step;
    for (int k = 0; k < 4; ++k) xs[k] = start_of(v[k]), xe[k] = end_of(v[k]);
    if (!may_collide(kind, xs, xe, thickness_)) return;
    for (int k = 0; k < 4; ++k) xe_step[k] = v[k] < n_ ? Vec3(cloth_.end.row(v[k])) : xe[k];
    const CCDResult r = arcsim_ ? continuous_collision_arcsim(kind, xs, xe)
                                : continuous_collision(kind, xs, xe, thickness_, &xe_step);
    if (r.hit)
      found.push_back(
          {query, a, b, {kind, v, r.t, r.normal, r.weights, r.bary, r.flags, xe, iteration}});
  };
  const long o = n_;
  const Faces& F = cloth_.faces;
  const Edges& E = cloth_.edges;
  const Faces& OF = obstacle_.faces;
  const Edges& OE = obstacle_.edges;
  if (incremental) {  // the traversals skip the subtrees without a moved primitive
    auto touched = [&](const auto& idx) {
      std::vector<char> flag(idx.rows(), 0);
      for (long i = 0; i < idx.rows(); ++i)
        for (long k = 0; k < idx.cols(); ++k) flag[i] = flag[i] || moved[idx(i, k)];
      return flag;
    };
    trees_.vtree.mark(moved);
    trees_.ftree.mark(touched(F));
    trees_.etree.mark(touched(E));
    for (BVH* t : {&trees_.obs_vtree, &trees_.obs_ftree, &trees_.obs_etree}) t->mark({});
  }
  auto queries = [&](auto marked) {
    constexpr bool M = decltype(marked)::value;
    // cloth vertex - obstacle face, obstacle vertex - cloth face, cloth edge - obstacle edge
    BVH::pairs<M>(trees_.vtree, trees_.obs_ftree, [&](int v, int f) {
      test(PairKind::VertexFace, {v, o + OF(f, 0), o + OF(f, 1), o + OF(f, 2)}, v, f);
    });
    ++query;
    BVH::pairs<M>(trees_.obs_vtree, trees_.ftree, [&](int v, int f) {
      test(PairKind::VertexFace, {o + v, F(f, 0), F(f, 1), F(f, 2)}, v, f);
    });
    ++query;
    BVH::pairs<M>(trees_.etree, trees_.obs_etree, [&](int e, int f) {
      test(PairKind::EdgeEdge, {E(e, 0), E(e, 1), o + OE(f, 0), o + OE(f, 1)}, e, f);
    });
    ++query;
    if (self_) {
      BVH::pairs<M>(trees_.vtree, trees_.ftree, [&](int v, int f) {
        if (F(f, 0) == v || F(f, 1) == v || F(f, 2) == v) return;
        test(PairKind::VertexFace, {v, F(f, 0), F(f, 1), F(f, 2)}, v, f);
      });
      ++query;
      trees_.etree.template self_pairs<M>([&](int a, int b) {
        if (E(a, 0) == E(b, 0) || E(a, 0) == E(b, 1) || E(a, 1) == E(b, 0) || E(a, 1) == E(b, 1))
          return;
        test(PairKind::EdgeEdge, {E(a, 0), E(a, 1), E(b, 0), E(b, 1)}, a, b);
      });
    }
  };
  if (incremental)
    queries(std::true_type{});
  else
    queries(std::false_type{});
  // A strict total order: a query reports a pair of primitives once.
  std::sort(found.begin(), found.end(), [](const Found& x, const Found& y) {
    if (x.query != y.query) return x.query < y.query;
    if (x.impact.verts != y.impact.verts) return x.impact.verts < y.impact.verts;
    if (x.a != y.a) return x.a < y.a;
    return x.b < y.b;
  });
  std::vector<Impact> out;
  out.reserve(found.size());
  for (const Found& f : found) out.push_back(f.impact);
  last_found_ = std::move(found);
  last_end_ = cloth_end;
  last_iteration_ = iteration;
  return out;
}

}  // namespace diffcloth::collision
