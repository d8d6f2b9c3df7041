#include "core/collision/detection.h"

#include <stdexcept>
#include <utility>
#include <string>

namespace diffcloth::collision {

namespace {

void check_indices(const Eigen::Ref<const Eigen::Matrix<long, Eigen::Dynamic, Eigen::Dynamic,
                                                        Eigen::RowMajor>>& idx,
                   long n, const char* name) {
  if (idx.size() == 0) return;
  if (idx.minCoeff() < 0 || idx.maxCoeff() >= n)
    throw std::invalid_argument(std::string(name) + ": expected vertex indices in [0, " +
                                std::to_string(n) + "), got range [" +
                                std::to_string(idx.minCoeff()) + ", " +
                                std::to_string(idx.maxCoeff()) + "]");
}

template <int K, typename Idx>
std::vector<AABB> swept_boxes(const Positions& s, const Positions& e, const Idx& idx,
                              double pad) {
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
                                     bool self_collision, double thickness)
    : cloth_(cloth), obstacle_(obstacle), self_(self_collision), thickness_(thickness),
      n_(cloth.start.rows()), vtree_(lease_.trees.vtree), ftree_(lease_.trees.ftree),
      etree_(lease_.trees.etree), obs_vtree_(lease_.trees.obs_vtree),
      obs_ftree_(lease_.trees.obs_ftree), obs_etree_(lease_.trees.obs_etree) {
  check_indices(cloth.faces, n_, "faces");
  check_indices(cloth.edges, n_, "edges");
  check_indices(obstacle.faces, obstacle.start.rows(), "obs_faces");
  check_indices(obstacle.edges, obstacle.start.rows(), "obs_edges");
  if (obstacle.end.rows() != obstacle.start.rows())
    throw std::invalid_argument("obs_end: expected as many rows as obs_start");
  const double pad = 0.5 * thickness + 1e-12;
  obs_vtree_.update(vertex_boxes(obstacle.start, obstacle.end, pad));
  obs_ftree_.update(swept_boxes<3>(obstacle.start, obstacle.end, obstacle.faces, pad));
  obs_etree_.update(swept_boxes<2>(obstacle.start, obstacle.end, obstacle.edges, pad));
}

void CollisionDetector::cloth_boxes(const Positions& end) {
  const double pad = 0.5 * thickness_ + 1e-12;
  vbox_ = vertex_boxes(cloth_.start, end, pad);
  fbox_ = swept_boxes<3>(cloth_.start, end, cloth_.faces, pad);
  ebox_ = swept_boxes<2>(cloth_.start, end, cloth_.edges, pad);
  if (!built_) {  // the trees a build gives; refits of them for the later rounds of the step
    vtree_.update(vbox_);
    ftree_.update(fbox_);
    etree_.update(ebox_);
    built_ = true;
  } else {
    vtree_.refit(vbox_);
    ftree_.refit(fbox_);
    etree_.refit(ebox_);
  }
}

std::vector<Impact> CollisionDetector::detect(const Positions& cloth_end, int iteration) {
  if (cloth_end.rows() != n_)
    throw std::invalid_argument("detect: expected " + std::to_string(n_) + " end positions");
  cloth_boxes(cloth_end);
  std::vector<Impact> out;
  auto start_of = [&](long g) -> Vec3 {
    return g < n_ ? Vec3(cloth_.start.row(g)) : Vec3(obstacle_.start.row(g - n_));
  };
  auto end_of = [&](long g) -> Vec3 {
    return g < n_ ? Vec3(cloth_end.row(g)) : Vec3(obstacle_.end.row(g - n_));
  };
  auto test = [&](PairKind kind, const std::array<long, 4>& v) {
    std::array<Vec3, 4> xs, xe, xe_step;
    for (int k = 0; k < 4; ++k) {
      xs[k] = start_of(v[k]), xe[k] = end_of(v[k]);
      xe_step[k] = v[k] < n_ ? Vec3(cloth_.end.row(v[k])) : xe[k];
    }
    const CCDResult r = continuous_collision(kind, xs, xe, thickness_, &xe_step);
    if (r.hit) out.push_back({kind, v, r.t, r.normal, r.weights, r.bary, r.flags, xe, iteration});
  };
  const long o = n_;
  const Faces& F = cloth_.faces;
  const Edges& E = cloth_.edges;
  const Faces& OF = obstacle_.faces;
  const Edges& OE = obstacle_.edges;
  // cloth vertex - obstacle face, obstacle vertex - cloth face, cloth edge - obstacle edge
  BVH::pairs(vtree_, obs_ftree_, [&](int v, int f) {
    test(PairKind::VertexFace, {v, o + OF(f, 0), o + OF(f, 1), o + OF(f, 2)});
  });
  BVH::pairs(obs_vtree_, ftree_, [&](int v, int f) {
    test(PairKind::VertexFace, {o + v, F(f, 0), F(f, 1), F(f, 2)});
  });
  BVH::pairs(etree_, obs_etree_, [&](int e, int f) {
    test(PairKind::EdgeEdge, {E(e, 0), E(e, 1), o + OE(f, 0), o + OE(f, 1)});
  });
  if (self_) {
    BVH::pairs(vtree_, ftree_, [&](int v, int f) {
      if (F(f, 0) == v || F(f, 1) == v || F(f, 2) == v) return;
      test(PairKind::VertexFace, {v, F(f, 0), F(f, 1), F(f, 2)});
    });
    etree_.self_pairs([&](int a, int b) {
      if (E(a, 0) == E(b, 0) || E(a, 0) == E(b, 1) || E(a, 1) == E(b, 0) || E(a, 1) == E(b, 1))
        return;
      test(PairKind::EdgeEdge, {E(a, 0), E(a, 1), E(b, 0), E(b, 1)});
    });
  }
  return out;
}

}  // namespace diffcloth::collision
