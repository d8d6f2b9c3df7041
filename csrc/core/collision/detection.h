// Broad phase (BVH over swept primitives) + narrow phase (CCD) for one time step of a cloth
// against itself and against obstacles. Vertex indices of impacts are global: cloth vertices
// 0..n-1, obstacle vertex j is n + j.
#pragma once

#include <Eigen/Core>

#include <array>
#include <vector>

#include "core/collision/bvh.h"
#include "core/collision/ccd.h"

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
  CollisionDetector(const SurfaceMesh& cloth, const SurfaceMesh& obstacle, bool self_collision,
                    double thickness);
  // Impacts of the motion cloth.start -> cloth_end (obstacles move start -> end).
  std::vector<Impact> detect(const Positions& cloth_end, int iteration);

  // The trees are kept (per thread) from one detector to the next, so that a later time step
  // refits them where that gives the trees a fresh build would.
  struct Trees {
    BVH vtree, ftree, etree, obs_vtree, obs_ftree, obs_etree;
  };
  class TreeLease {  // the kept trees while this detector lives, or fresh ones
   public:
    TreeLease();
    ~TreeLease();
    TreeLease(const TreeLease&) = delete;
    TreeLease& operator=(const TreeLease&) = delete;
    Trees trees;

   private:
    bool leased_ = false;
  };

 private:
  void cloth_boxes(const Positions& end);
  const SurfaceMesh& cloth_;
  const SurfaceMesh& obstacle_;
  bool self_;
  double thickness_;
  long n_;
  std::vector<AABB> vbox_, fbox_, ebox_;
  TreeLease lease_;
  BVH &vtree_, &ftree_, &etree_, &obs_vtree_, &obs_ftree_, &obs_etree_;
  bool built_ = false;
};

}  // namespace diffcloth::collision
