// Broad phase (BVH over swept primitives) + narrow phase (CCD) for one time step of a cloth
// against itself and against obstacles. Vertex indices of impacts are global: cloth vertices
// 0..n-1, obstacle vertex j is n + j.
//
// Collision aliases (core/aliases.h): cloth primitives whose vertices share a representative
// count as sharing that vertex, and their pair is skipped, as a pair sharing a vertex is.
#pragma once

#include <Eigen/Core>
#include <array>
#include <vector>

#include "core/aliases.h"
#include "core/collision/bvh.h"
#include "core/collision/ccd.h"
#include "core/collision/mesh_trees.h"
#include "core/parallel.h"

namespace diffcloth::collision {

using Positions = Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor>;
using Faces = Eigen::Matrix<long, Eigen::Dynamic, 3, Eigen::RowMajor>;
using Edges = Eigen::Matrix<long, Eigen::Dynamic, 2, Eigen::RowMajor>;

struct Impact {
  PairKind kind;
  std::array<long, 4> verts;  // VF: (p, a, b, c); EE: (p0, p1, q0, q1); global indices
  double t;
  Vec3 normal;
  std::array<double, 4> weights;
  std::array<double, 2> bary;
  int flags;
  std::array<Vec3, 4> x_end;  // end positions of the motion it was detected on
  int iteration;              // detection round (0: the motion x_start -> x_end)
};

struct SurfaceMesh {
  Positions start, end;
  Faces faces;
  Edges edges;
};

class CollisionDetector {
 public:
  // Throws std::invalid_argument on indices out of range or mismatched shapes.
  // reuse_trees false: the broad phase's trees are built anew (the same impacts).
  // aliases: empty (none) or n representatives (check_aliases, core/aliases.h).
  CollisionDetector(const SurfaceMesh& cloth, const SurfaceMesh& obstacle, bool self_collision,
                    double thickness, bool arcsim_narrow_phase = false,
                    const ParallelFor& pfor = serial_loop, bool reuse_trees = true,
                    std::vector<int64_t> aliases = {});
  // Impacts of the motion cloth.start -> cloth_end (obstacles move start -> end), in an order
  // that depends on the pairs only (not on the trees): by query (cloth vertex - obstacle face,
  // obstacle vertex - cloth face, cloth edge - obstacle edge, cloth vertex - cloth face, cloth
  // edge - cloth edge), then by global vertex indices, then by primitive indices. A call with
  // iteration k > 0 right after the call with k - 1 tests only the pairs with a cloth vertex
  // whose end position changed in between and carries over the previous impacts of the others
  // (their motion is the same, so is their outcome).
  std::vector<Impact> detect(const Positions& cloth_end, int iteration);

  CollisionDetector(const CollisionDetector&) = delete;
  CollisionDetector& operator=(const CollisionDetector&) = delete;

  // The broad phase's trees, kept per thread from one detector to the next
  // (collision/mesh_trees.h): the cloth's refitted to each round's motion (built anew now and
  // then), the obstacle's kept while it does not move and refitted while it moves.
  // own_frame: the cloth's trees for the self queries, over the motion less its mean
  // displacement (where that is longer than two mean edges and halves the mean motion).
  struct Trees {
    MeshTrees cloth, obstacle, own_frame;
  };
  // How the obstacle's trees were met by this detector.
  TreeFit obstacle_fit() const { return obstacle_fit_; }

 private:
  // An impact with its query and the primitives (leaves) it was found on: the sort key.
  struct Found {
    int query, a, b;
    Impact impact;
  };
  std::vector<Found> last_found_;  // the impacts of the previous call, its end positions
  Positions last_end_;
  Positions moving_end_;    // the end positions less the mean displacement (self queries)
  double mean_edge_ = 0.0;  // the cloth's mean edge length at its start positions
  int last_iteration_ = -2;
  const SurfaceMesh& cloth_;
  const SurfaceMesh& obstacle_;
  bool self_;
  double thickness_;
  bool arcsim_;  // ArcSim's narrow phase (continuous_collision_arcsim)
  ParallelFor pfor_;
  bool reuse_trees_;
  std::vector<int64_t> aliases_;  // the cloth vertices' representatives, or empty
  long n_;
  ThreadKept<Trees> kept_;
  Trees& trees_;
  TreeFit obstacle_fit_ = TreeFit::Built;
};

}  // namespace diffcloth::collision
