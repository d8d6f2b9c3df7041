// The impact zones of a set of constraints and each zone's QP data, shared by the zones' solve
// (impact_zones_solve.cpp) and backward (impact_zones_backward.cpp); built in impact_zones.cpp.
#pragma once

#include <vector>

#include "core/collision/impact_zones.h"

namespace diffcloth::collision::detail {

// One impact zone: its cloth vertices and its constraints.
struct Zone {
  std::vector<long> verts;  // cloth vertices, sorted
  std::vector<long> cons;   // constraint indices
};

// The zones of the constraints (connected over shared cloth vertices); `zone` receives each
// constraint's zone id.
std::vector<Zone> zones_of(const std::vector<ZoneConstraint>& cons, long n,
                           std::vector<long>& zone);

// The position of cloth vertex v in the zone's (sorted) vertices.
long local_of(const Zone& zone, long v);

// Local QP data of one zone: variables are the xyz of its vertices.
void zone_qp(const Zone& zone, const std::vector<ZoneConstraint>& cons, SparseRowMatrix& G,
             Eigen::VectorXd& h);

}  // namespace diffcloth::collision::detail
