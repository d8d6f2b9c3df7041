// Disjoint-set forest on an index array (parent[i] == i at a root), for grouping constraints
// that share vertices or variables.
#pragma once

#include <vector>

namespace diffcloth::collision {

// Root of a's set, halving the path on the way.
inline long union_find_root(std::vector<long>& parent, long a) {
  while (parent[a] != a) a = parent[a] = parent[parent[a]];
  return a;
}

}  // namespace diffcloth::collision
