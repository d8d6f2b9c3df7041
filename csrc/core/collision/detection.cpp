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

// Cloth trees are built anew after this many refits.
constexpr int kMaxTreeRefits = 64;

// Parts each query's traversal is cut into (BVH::split), the tasks of the narrow phase.
constexpr size_t kQueryParts = 64;

}  // namespace

CollisionDetector::CollisionDetector(const SurfaceMesh& cloth, const SurfaceMesh& obstacle,
                                     bool self_collision, double thickness,
                                     bool arcsim_narrow_phase, const ParallelFor& pfor,
                                     bool reuse_trees, std::vector<int64_t> aliases)
    : cloth_(cloth),
      obstacle_(obstacle),
      self_(self_collision),
      thickness_(thickness),
      arcsim_(arcsim_narrow_phase),
      pfor_(pfor),
      reuse_trees_(reuse_trees),
      aliases_(std::move(aliases)),
      n_(cloth.start.rows()),
      trees_(kept_.value) {
  check_indices(cloth.faces, n_, "faces");
  check_indices(cloth.edges, n_, "edges");
  check_indices(obstacle.faces, obstacle.start.rows(), "obs_faces");
  check_indices(obstacle.edges, obstacle.start.rows(), "obs_edges");
  check_aliases(aliases_, n_);
  if (obstacle.end.rows() != obstacle.start.rows())
    throw std::invalid_argument("obs_end: expected as many rows as obs_start");
  // The mean edge length at the start positions (the own frame's bound in detect).
  for (long e = 0; e < cloth.edges.rows(); ++e)
    mean_edge_ += (cloth.start.row(cloth.edges(e, 0)) - cloth.start.row(cloth.edges(e, 1))).norm();
  if (cloth.edges.rows() > 0) mean_edge_ /= double(cloth.edges.rows());
  const SurfaceMesh& ob = obstacle;
  obstacle_fit_ = trees_.obstacle.fit(ob.start.data(), ob.end.data(), ob.start.rows(),
                                      ob.faces.data(), ob.faces.rows(), ob.edges.data(),
                                      ob.edges.rows(), 0.5 * thickness + 1e-12, 0, reuse_trees);
}

std::vector<Impact> CollisionDetector::detect(const Positions& cloth_end, int iteration) {
  if (cloth_end.rows() != n_)
    throw std::invalid_argument("detect: expected " + std::to_string(n_) + " end positions");
  const double pad = 0.5 * thickness_ + 1e-12;
  trees_.cloth.fit(cloth_.start.data(), cloth_end.data(), n_, cloth_.faces.data(),
                   cloth_.faces.rows(), cloth_.edges.data(), cloth_.edges.rows(), pad,
                   kMaxTreeRefits, reuse_trees_ || iteration > 0);
  // Cloth-cloth contact depends on the relative motion only: subtracting one displacement d,
  // linearly in time, from every cloth vertex keeps each trajectory straight and every
  // pair's distance at every time. So the self queries' boxes may sweep the motion
  // start -> end - d, with d the mean displacement: a cloth flying fast sweeps boxes that all
  // overlap one another, in its own frame small ones. The narrow phase still runs on the
  // world positions (the same impacts: only pairs that cannot meet are culled earlier). It
  // pays where d is longer than two mean edges (shorter, the world's boxes grow by a cell or
  // two, and a second set of trees costs more than it culls) and where it at least halves
  // the vertices' mean motion (a cloth partly at rest would sweep its resting part by -d).
  bool own_frame = false;
  if (self_ && mean_edge_ > 0.0) {
    const Positions disp = cloth_end - cloth_.start;
    const Vec3 d = disp.colwise().mean().transpose();
    if (d.norm() > std::max(thickness_, 2.0 * mean_edge_)) {
      const double world = disp.rowwise().norm().mean();
      const double own = (disp.rowwise() - d.transpose()).rowwise().norm().mean();
      own_frame = own < 0.5 * world;
    }
    if (own_frame) {
      moving_end_ = cloth_end.rowwise() - d.transpose();
      trees_.own_frame.fit(cloth_.start.data(), moving_end_.data(), n_, cloth_.faces.data(),
                           cloth_.faces.rows(), cloth_.edges.data(), cloth_.edges.rows(), pad,
                           kMaxTreeRefits, reuse_trees_ || iteration > 0);
    }
  }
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
  // One candidate pair of primitives (a, b) of query `query`: narrow phase into `out`.
  auto test = [&](std::vector<Found>& out, int query, PairKind kind, const std::array<long, 4>& v,
                  int a, int b) {
    if (incremental && unmoved(v)) return;  // carried over above, or clean as before
    std::array<Vec3, 4> xs, xe, xe_step;
    for (int k = 0; k < 4; ++k) xs[k] = start_of(v[k]), xe[k] = end_of(v[k]);
    if (!may_collide(kind, xs, xe, thickness_)) return;
    for (int k = 0; k < 4; ++k) xe_step[k] = v[k] < n_ ? Vec3(cloth_.end.row(v[k])) : xe[k];
    const CCDResult r = arcsim_ ? continuous_collision_arcsim(kind, xs, xe)
                                : continuous_collision(kind, xs, xe, thickness_, &xe_step, true);
    if (r.hit)
      out.push_back(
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
    const std::vector<char> tf = touched(F), te = touched(E);
    trees_.cloth.mark(moved, tf, te);
    if (own_frame) trees_.own_frame.mark(moved, tf, te);
    trees_.obstacle.mark({}, {}, {});
  }
  // The queries' traversals, cut into parts (a fixed cut, whatever the threads), run as tasks;
  // each part collects its impacts apart, and the sort below orders them all.
  struct Query {
    const BVH *a, *b;
    bool same;
    int id;
  };
  const MeshTrees &ct = trees_.cloth, &ot = trees_.obstacle;
  const MeshTrees& st = own_frame ? trees_.own_frame : trees_.cloth;
  std::vector<Query> queries = {{&ct.vertices(), &ot.faces(), false, 0},
                                {&ot.vertices(), &ct.faces(), false, 1},
                                {&ct.edges(), &ot.edges(), false, 2}};
  if (self_) {
    queries.push_back({&st.vertices(), &st.faces(), false, 3});
    queries.push_back({&st.edges(), nullptr, true, 4});
  }
  // Collision aliases (core/aliases.h): primitives sharing a representative share that vertex.
  const AliasMap alias(aliases_);
  const bool aliased = !alias.empty();
  // The candidate pair (i, j) of leaves of query q.
  auto candidate = [&](std::vector<Found>& out, int q, int i, int j) {
    switch (q) {
      case 0:  // cloth vertex - obstacle face
        return test(out, q, PairKind::VertexFace, {i, o + OF(j, 0), o + OF(j, 1), o + OF(j, 2)}, i,
                    j);
      case 1:  // obstacle vertex - cloth face
        return test(out, q, PairKind::VertexFace, {o + i, F(j, 0), F(j, 1), F(j, 2)}, i, j);
      case 2:  // cloth edge - obstacle edge
        return test(out, q, PairKind::EdgeEdge, {E(i, 0), E(i, 1), o + OE(j, 0), o + OE(j, 1)}, i,
                    j);
      case 3:  // cloth vertex - cloth face
        if (F(j, 0) == i || F(j, 1) == i || F(j, 2) == i) return;
        if (aliased && alias.shares(i, &F(j, 0), 3)) return;
        return test(out, q, PairKind::VertexFace, {i, F(j, 0), F(j, 1), F(j, 2)}, i, j);
      default:  // cloth edge - cloth edge
        if (E(i, 0) == E(j, 0) || E(i, 0) == E(j, 1) || E(i, 1) == E(j, 0) || E(i, 1) == E(j, 1))
          return;
        if (aliased && (alias.shares(E(i, 0), &E(j, 0), 2) || alias.shares(E(i, 1), &E(j, 0), 2)))
          return;
        return test(out, q, PairKind::EdgeEdge, {E(i, 0), E(i, 1), E(j, 0), E(j, 1)}, i, j);
    }
  };
  auto run = [&](auto marked) {
    constexpr bool M = decltype(marked)::value;
    struct Task {
      const Query* q;
      BVH::Part part;
    };
    std::vector<Task> tasks;
    for (const Query& q : queries)
      for (const BVH::Part& part : BVH::split<M>(*q.a, q.b ? *q.b : *q.a, q.same, kQueryParts))
        tasks.push_back({&q, part});
    std::vector<std::vector<Found>> parts(tasks.size());
    run_tasks(pfor_, long(tasks.size()), [&](int64_t t) {
      const Query& q = *tasks[t].q;
      BVH::run_part<M>(*q.a, q.b ? *q.b : *q.a, q.same, tasks[t].part,
                       [&](int i, int j) { candidate(parts[t], q.id, i, j); });
    });
    for (std::vector<Found>& part : parts) found.insert(found.end(), part.begin(), part.end());
  };
  if (incremental)
    run(std::true_type{});
  else
    run(std::false_type{});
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
