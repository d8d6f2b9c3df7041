// The collision response of a step (impact_zones.h, resolve_collisions): detection and the zones'
// QPs round after round, then the rigid fallback until detection is clean.
#include <algorithm>
#include <chrono>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/collision/impact_zones.h"

namespace diffcloth::collision {

namespace {

// The impacts, earliest first, that share no cloth vertex with an earlier one.
std::vector<Impact> independent_impacts(std::vector<Impact> found, long n) {
  std::stable_sort(found.begin(), found.end(),
                   [](const Impact& a, const Impact& b) { return a.t < b.t; });
  std::vector<char> used(n, 0);
  std::vector<Impact> kept;
  for (const Impact& imp : found) {
    bool conflict = false;
    for (long g : imp.verts) conflict = conflict || (g < n && used[g]);
    if (conflict) continue;
    for (long g : imp.verts)
      if (g < n) used[g] = 1;
    kept.push_back(imp);
  }
  return kept;
}

}  // namespace

CollisionResult resolve_collisions(const SurfaceMesh& cloth, const Eigen::VectorXd& vertex_mass,
                                   const SurfaceMesh& obstacle, const CollisionOptions& options) {
  const auto t_begin = std::chrono::steady_clock::now();
  double detect_s = 0;
  const long n = cloth.start.rows();
  if (cloth.end.rows() != n)
    throw std::invalid_argument("x_end: expected " + std::to_string(n) + " rows, got " +
                                std::to_string(cloth.end.rows()));
  if (vertex_mass.size() != n)
    throw std::invalid_argument("mass: expected " + std::to_string(n) + " entries");
  CollisionDetector detector(cloth, obstacle, options.self_collision, options.thickness,
                             options.arcsim_narrow_phase, options.pfor, options.reuse_trees,
                             options.aliases);
  detect_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - t_begin).count();
  auto timed_detect = [&](const Positions& end, int iteration) {
    const auto t0 = std::chrono::steady_clock::now();
    std::vector<Impact> found = detector.detect(end, iteration);
    detect_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    return found;
  };
  CollisionResult res;
  res.status.obstacle_trees = detector.obstacle_fit();
  res.z = cloth.end;
  res.frozen.assign(n, 0);
  MoveBound bound;
  bound.start = &cloth.start;
  double obstacle_motion = 0;
  for (long v = 0; v < obstacle.start.rows(); ++v)
    obstacle_motion =
        std::max(obstacle_motion, (obstacle.end.row(v) - obstacle.start.row(v)).norm());
  bound.slack = 2 * options.thickness + obstacle_motion;
  std::vector<ZoneConstraint> cons;
  std::vector<char> hint;  // per constraint: its key is in options.active_hint
  ZoneSolution sol;
  bool clean = false, failed = false;
  std::vector<Impact> fresh;
  const std::vector<ContactKey>& keys = options.active_hint;
  auto record = [&](const std::vector<Impact>& found) {  // impacts and their constraints
    for (const Impact& imp : found) {
      res.impacts.push_back(imp);
      cons.push_back(zone_constraint(imp, n, obstacle.end, options.thickness));
      hint.push_back(!keys.empty() &&
                     std::binary_search(keys.begin(), keys.end(), contact_key(imp)));
    }
  };
  auto add_work = [](ZoneWork& to, const ZoneWork& w) {
#define DC_ADD_WORK(name, doc) to.name += w.name;
    DC_ZONE_WORK(DC_ADD_WORK)
#undef DC_ADD_WORK
  };
  using clock = std::chrono::steady_clock;
  for (int it = 0;; ++it) {
    CollisionRound round;
    round.round = it;
    const double detect_before = detect_s;
    fresh = timed_detect(res.z, it);
    if (options.independent_impacts) fresh = independent_impacts(fresh, n);
    round.impacts = long(fresh.size());
    round.detection_seconds = detect_s - detect_before;
    if (fresh.empty()) {
      res.rounds.push_back(round);
      clean = true;
      break;
    }
    record(fresh);
    if (it == options.max_iterations) {  // impacts remain after the last solve
      res.rounds.push_back(round);
      break;
    }
    res.status.iterations = it + 1;
    const auto t_solve = clock::now();
    sol = solve_impact_zones(cloth.end, vertex_mass, cons, it > 0 ? &sol : nullptr, hint, bound,
                             options.pfor, true, options.guess_starts);
    round.zones = sol.zones;
    round.work = sol.work;
    add_work(res.status.work, sol.work);
    round.response_seconds = std::chrono::duration<double>(clock::now() - t_solve).count();
    res.rounds.push_back(round);
    res.z = sol.z;
    for (char f : sol.failed) failed = failed || f;
    if (failed) break;
  }

  std::vector<long> zone = sol.zone;
  long zones = sol.zones;
  if (!clean) {
    const auto t_fallback = clock::now();
    const double detect_before = detect_s;
    // Rigid fallback: failed zones, and the impacts still found after the last solve, keep
    // their start-of-step positions; the frozen set grows by whole zones until detection is
    // clean.
    res.status.fallback = true;
    for (char b : sol.bounded) res.status.bounded_zones += b;
    for (size_t i = 0; i < sol.zone.size(); ++i)
      if (sol.failed[sol.zone[i]])
        for (long v : cons[i].verts)
          if (v >= 0) res.frozen[v] = 1;
    auto freeze_impact_vertices = [&](const std::vector<Impact>& imps) {
      for (const Impact& imp : imps)
        for (long g : imp.verts)
          if (g < n) res.frozen[g] = 1;
    };
    freeze_impact_vertices(fresh);
    zone = impact_zone_ids(cons, n, zones);
    std::vector<char> freeze_zone(zones, 0);
    for (int round = 0; round <= n + 1; ++round) {
      for (size_t i = 0; i < cons.size(); ++i)
        for (long v : cons[i].verts)
          if (v >= 0 && res.frozen[v]) freeze_zone[zone[i]] = 1;
      for (size_t i = 0; i < cons.size(); ++i)
        if (freeze_zone[zone[i]])
          for (long v : cons[i].verts)
            if (v >= 0) res.frozen[v] = 1;
      for (long v = 0; v < n; ++v)
        if (res.frozen[v]) res.z.row(v) = cloth.start.row(v);
      fresh = timed_detect(res.z, -1);
      if (fresh.empty()) {
        clean = true;
        break;
      }
      record(fresh);
      freeze_impact_vertices(fresh);
      zone = impact_zone_ids(cons, n, zones);
      freeze_zone.assign(zones, 0);
    }
    // A zone that is not frozen keeps the QP solution computed for it. Count the zones (over
    // all impacts, fallback rounds included) that hold a frozen vertex.
    zone = impact_zone_ids(cons, n, zones);
    std::vector<char> frozen_zone(zones, 0);
    for (size_t i = 0; i < cons.size(); ++i)
      for (long v : cons[i].verts)
        if (v >= 0 && res.frozen[v]) frozen_zone[zone[i]] = 1;
    res.status.fallback_zones = 0;
    for (char f : frozen_zone) res.status.fallback_zones += f;
    CollisionRound round;
    round.round = -1;
    round.zones = res.status.fallback_zones;
    round.detection_seconds = detect_s - detect_before;
    round.response_seconds =
        std::chrono::duration<double>(clock::now() - t_fallback).count() - round.detection_seconds;
    res.rounds.push_back(round);
  }

  res.lambda.setZero(long(res.impacts.size()));
  res.in_qp.assign(res.impacts.size(), 0);
  res.settled.assign(res.impacts.size(), 0);
  for (size_t i = 0; i < res.impacts.size(); ++i) {
    bool frozen = false;
    for (long v : cons[i].verts) frozen = frozen || (v >= 0 && res.frozen[v]);
    res.in_qp[i] = !frozen;
    if (!frozen && i < size_t(sol.lambda.size())) {
      res.lambda[long(i)] = sol.lambda[long(i)];
      res.settled[i] = sol.lambda[long(i)] > 0 && sol.strict[sol.zone[i]];
    }
  }
  res.status.impacts = long(res.impacts.size());
  res.status.zones = zones;
  res.status.converged = clean && !res.status.fallback;
  const double total =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t_begin).count();
  res.status.detection_seconds = detect_s;
  res.status.response_seconds = total - detect_s;
  return res;
}

}  // namespace diffcloth::collision
