// The impact zones (impact_zones.h): the zones of a set of constraints, each zone's QP data, and
// the QP constraint of an impact and its key.
#include "core/collision/impact_zones.h"

#include <algorithm>
#include <numeric>
#include <stdexcept>
#include <string>

#include "core/collision/impact_zones_internal.h"
#include "core/collision/union_find.h"

namespace diffcloth::collision {

namespace detail {

std::vector<Zone> zones_of(const std::vector<ZoneConstraint>& cons, long n,
                           std::vector<long>& zone) {
  long count = 0;
  zone = impact_zone_ids(cons, n, count);
  std::vector<Zone> zs(count);
  std::vector<long> seen(n, -1);
  for (size_t i = 0; i < cons.size(); ++i) {
    Zone& z = zs[zone[i]];
    z.cons.push_back(long(i));
    for (long v : cons[i].verts)
      if (v >= 0 && seen[v] != zone[i]) seen[v] = zone[i], z.verts.push_back(v);
  }
  for (Zone& z : zs) std::sort(z.verts.begin(), z.verts.end());
  return zs;
}

long local_of(const Zone& zone, long v) {
  return long(std::lower_bound(zone.verts.begin(), zone.verts.end(), v) - zone.verts.begin());
}

void zone_qp(const Zone& zone, const std::vector<ZoneConstraint>& cons, SparseRowMatrix& G,
             Eigen::VectorXd& h) {
  const long nv = long(zone.verts.size()), m = long(zone.cons.size());
  std::vector<Eigen::Triplet<double, long>> trip;
  h.resize(m);
  for (long r = 0; r < m; ++r) {
    const ZoneConstraint& c = cons[zone.cons[r]];
    h[r] = c.h;
    for (int k = 0; k < 4; ++k) {
      if (c.verts[k] < 0 || c.weights[k] == 0) continue;
      for (int d = 0; d < 3; ++d)
        trip.emplace_back(r, 3 * local_of(zone, c.verts[k]) + d, c.weights[k] * c.normal[d]);
    }
  }
  G.resize(m, 3 * nv);
  G.setFromTriplets(trip.begin(), trip.end());  // duplicates (a vertex twice) are summed
}

}  // namespace detail

std::vector<long> impact_zone_ids(const std::vector<ZoneConstraint>& cons, long n, long& zones) {
  std::vector<long> parent(n);
  std::iota(parent.begin(), parent.end(), 0L);
  std::vector<long> first(cons.size(), -1);
  for (size_t i = 0; i < cons.size(); ++i)
    for (long v : cons[i].verts) {
      if (v < 0) continue;
      if (v >= n)
        throw std::invalid_argument("impact verts: expected cloth indices < " + std::to_string(n) +
                                    " or -1, got " + std::to_string(v));
      if (first[i] < 0)
        first[i] = v;
      else
        parent[union_find_root(parent, v)] = union_find_root(parent, first[i]);
    }
  std::vector<long> id_of_root(n, -1), zone(cons.size(), -1);
  zones = 0;
  for (size_t i = 0; i < cons.size(); ++i) {
    if (first[i] < 0) throw std::invalid_argument("impact without a cloth vertex");
    const long r = union_find_root(parent, first[i]);
    if (id_of_root[r] < 0) id_of_root[r] = zones++;
    zone[i] = id_of_root[r];
  }
  return zone;
}

ContactKey contact_key(const Impact& impact) {
  return {long(impact.kind), impact.verts[0], impact.verts[1], impact.verts[2], impact.verts[3]};
}

ZoneConstraint zone_constraint(const Impact& impact, long n, const Positions& obstacle_end,
                               double thickness) {
  ZoneConstraint c;
  c.normal = impact.normal;
  c.weights = impact.weights;
  c.h = -thickness;
  for (int k = 0; k < 4; ++k) {
    const long g = impact.verts[k];
    if (g < n) {
      c.verts[k] = g;
    } else {
      c.verts[k] = -1;
      c.h += impact.weights[k] * impact.normal.dot(Vec3(obstacle_end.row(g - n)));
    }
  }
  return c;
}

}  // namespace diffcloth::collision
