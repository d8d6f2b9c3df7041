// Collision aliases: the vertices of a seam left unwelded (coincident at rest, sharing no edge)
// taken as one vertex by the collision topology only. An alias map gives each cloth vertex its
// representative (itself when it has none); two primitives whose vertices share a
// representative count as sharing that vertex, so their pair is skipped by the proximity pairs
// (proximity.h), the continuous detection (collision/detection.h) and the static crossing check
// (collision/intersections.h), as a pair sharing a vertex is. The elastic model keeps the
// vertices apart. An empty map means no aliases (every vertex its own representative).
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

namespace diffcloth {

// Throws std::invalid_argument unless `aliases` is empty or an alias map of n vertices: n
// entries in [0, n), each entry's representative its own (aliases[aliases[i]] == aliases[i]).
inline void check_aliases(const std::vector<int64_t>& aliases, int64_t n) {
  if (aliases.empty()) return;
  if (static_cast<int64_t>(aliases.size()) != n)
    throw std::invalid_argument("aliases: expected " + std::to_string(n) + " entries, got " +
                                std::to_string(aliases.size()));
  for (int64_t i = 0; i < n; ++i) {
    const int64_t r = aliases[i];
    if (r < 0 || r >= n)
      throw std::invalid_argument("aliases: entry " + std::to_string(i) + " is " +
                                  std::to_string(r) + ", expected a vertex in [0, " +
                                  std::to_string(n) + ")");
    if (aliases[r] != r)
      throw std::invalid_argument(
          "aliases: the representative " + std::to_string(r) + " of vertex " + std::to_string(i) +
          " is not its own (it maps to " + std::to_string(aliases[r]) + ")");
  }
}

// The representatives of an alias map; vertices at or past its size (obstacle vertices, or
// every vertex of an empty map) are their own.
class AliasMap {
 public:
  explicit AliasMap(const std::vector<int64_t>& aliases) : a_(aliases) {}
  bool empty() const { return a_.empty(); }
  int64_t operator()(int64_t v) const { return v < static_cast<int64_t>(a_.size()) ? a_[v] : v; }
  // Whether vertex v shares a representative with one of the k vertices w.
  bool shares(int64_t v, const int64_t* w, int k) const {
    const int64_t r = (*this)(v);
    for (int j = 0; j < k; ++j)
      if ((*this)(w[j]) == r) return true;
    return false;
  }

 private:
  const std::vector<int64_t>& a_;
};

}  // namespace diffcloth
