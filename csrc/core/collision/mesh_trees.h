// The three broad-phase trees of a triangle mesh (vertices, faces, edges), kept from one call
// to the next: an obstacle that did not move keeps its trees as they are, one that moved has
// them refitted to its new boxes, and a new mesh (other index arrays or vertex count) gets
// them built anew. The boxes cover each primitive's positions at two times (the motion over a
// step; the same positions twice for a box of the current positions), inflated by a pad.
//
// The queries report the same pairs from a kept, a refitted or a new tree (only their order
// differs, which the callers do not depend on).
#pragma once

#include <cstdint>
#include <utility>
#include <vector>

#include "core/collision/bvh.h"

namespace diffcloth::collision {

// How fit() met the trees.
enum class TreeFit : int { Built = 0, Refitted = 1, Kept = 2 };

class MeshTrees {
 public:
  // The trees for vertex positions x0 and x1 (3 nv each, row-major), faces (3 nf) and edges
  // (2 ne) indexing them, pad >= 0. `max_refits` > 0: build anew after that many refits
  // (cloth, whose shape drifts from the one the trees were built for); 0: refit for ever (a
  // rigidly moving obstacle). `reuse` false: build anew (and keep those).
  TreeFit fit(const double* x0, const double* x1, int64_t nv, const int64_t* faces, int64_t nf,
              const int64_t* edges, int64_t ne, double pad, int max_refits, bool reuse = true);
  // Marks the leaves of the three trees for their Marked queries (BVH::mark).
  void mark(const std::vector<char>& v, const std::vector<char>& f, const std::vector<char>& e) {
    vtree_.mark(v), ftree_.mark(f), etree_.mark(e);
  }
  const BVH& vertices() const { return vtree_; }
  const BVH& faces() const { return ftree_; }
  const BVH& edges() const { return etree_; }

 private:
  BVH vtree_, ftree_, etree_;
  std::vector<double> x0_, x1_;  // the positions the boxes were computed at
  std::vector<int64_t> faces_, edges_;
  double pad_ = -1;
  int refits_ = 0;
  std::vector<AABB> vbox_, fbox_, ebox_;  // scratch
};

// A T kept per thread from one user to the next (trees refitted by the next call); a user
// that finds it taken (nested use) gets a fresh T of its own.
template <class T>
class ThreadKept {
 public:
  ThreadKept() {
    Slot& s = slot();
    if (s.taken) return;
    value = std::move(s.value);
    s.taken = taken_ = true;
  }
  ~ThreadKept() {
    if (!taken_) return;
    Slot& s = slot();
    s.value = std::move(value);
    s.taken = false;
  }
  ThreadKept(const ThreadKept&) = delete;
  ThreadKept& operator=(const ThreadKept&) = delete;
  T value;

 private:
  struct Slot {
    T value;
    bool taken = false;
  };
  static Slot& slot() {
    thread_local Slot s;
    return s;
  }
  bool taken_ = false;
};

}  // namespace diffcloth::collision
