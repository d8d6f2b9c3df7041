// Replicas of a ClothTopology for steps on several threads at once. The topology's solver
// (core/cholmod_solver.h) holds one CHOLMOD workspace behind a lock, so the steps of one
// topology factorize one after another; a replica has the same pattern, block maps and
// symbolic analysis (copied, not redone: the same ordering, hence the same factors bit for
// bit) with a workspace and lock of its own.
#pragma once

#include <memory>

#include "core/implicit_step.h"

namespace diffcloth {

// A copy of `t` (finalized) whose factorizations do not wait for those of `t`.
std::shared_ptr<ClothTopology> replicate_topology(const ClothTopology& t);

}  // namespace diffcloth
