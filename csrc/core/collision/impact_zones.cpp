#include "core/collision/impact_zones.h"

#include <algorithm>
#include <chrono>
#include <limits>
#include <numeric>
#include <stdexcept>
#include <string>

#include "core/collision/stats.h"
#include "core/collision/union_find.h"

namespace diffcloth::collision {

namespace {

// Zones holding fewer constraints than this in all are solved in the calling thread.
constexpr long kParallelZoneConstraints = 256;

struct Zone {
  std::vector<long> verts;  // cloth vertices, sorted
  std::vector<long> cons;   // constraint indices
};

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

// The position of cloth vertex v in the zone's (sorted) vertices.
long local_of(const Zone& zone, long v) {
  return long(std::lower_bound(zone.verts.begin(), zone.verts.end(), v) - zone.verts.begin());
}

// Local QP data of one zone: variables are the xyz of its vertices.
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

ZoneSolution solve_impact_zones(const Positions& x, const Eigen::VectorXd& vertex_mass,
                                const std::vector<ZoneConstraint>& cons,
                                const ZoneSolution* previous, const std::vector<char>& hint,
                                const MoveBound& bound, const ParallelFor& pfor, bool verify_guess,
                                bool guess_starts) {
  const long n = x.rows();
  if (vertex_mass.size() != n)
    throw std::invalid_argument("mass: expected " + std::to_string(n) + " vertex masses, got " +
                                std::to_string(vertex_mass.size()));
  ZoneSolution sol;
  sol.z = x;
  sol.lambda.setZero(long(cons.size()));
  std::vector<Zone> zones = zones_of(cons, n, sol.zone);
  sol.zones = long(zones.size());
  sol.failed.assign(zones.size(), 0);
  sol.bounded.assign(zones.size(), 0);
  sol.strict.assign(zones.size(), 0);
  sol.factors.assign(zones.size(), nullptr);
  const long prev_count = previous ? long(previous->zone.size()) : 0;
  std::vector<long> prev_size(previous ? previous->zones : 0, 0);
  for (long i = 0; i < prev_count; ++i) ++prev_size[previous->zone[i]];
  // Zones unchanged since the previous round keep their solution; the others are QPs.
  std::vector<long> todo;
  for (size_t zi = 0; zi < zones.size(); ++zi) {
    const Zone& zone = zones[zi];
    if (prev_count > 0) {
      const long pz = zone.cons[0] < prev_count ? previous->zone[zone.cons[0]] : -1;
      bool same = pz >= 0 && prev_size[pz] == long(zone.cons.size());
      for (size_t r = 0; same && r < zone.cons.size(); ++r)
        same = zone.cons[r] < prev_count && previous->zone[zone.cons[r]] == pz;
      if (same) {  // same QP, same solution
        sol.failed[zi] = previous->failed[pz];
        sol.bounded[zi] = previous->bounded[pz];
        sol.strict[zi] = previous->strict[pz];
        for (long v : zone.verts) sol.z.row(v) = previous->z.row(v);
        for (long c : zone.cons) sol.lambda[c] = previous->lambda[c];
        if (pz < long(previous->factors.size())) sol.factors[zi] = previous->factors[pz];
        ++sol.work.kept;
        continue;
      }
    }
    todo.push_back(long(zi));
  }
  // Largest first, so that the workers end together.
  std::stable_sort(todo.begin(), todo.end(),
                   [&](long a, long b) { return zones[a].cons.size() > zones[b].cons.size(); });
  std::vector<QPResult> results(todo.size());
  std::vector<long> hinted(todo.size(), 0);
  std::vector<char> guessed(todo.size(), 0), retried(todo.size(), 0);
  long total = 0;  // constraints to solve: few are not worth waking other threads for
  for (long zi : todo) total += long(zones[zi].cons.size());
  const ParallelFor serial = serial_loop;
  run_tasks(total < kParallelZoneConstraints ? serial : pfor, long(todo.size()), [&](int64_t task) {
    const long zi = todo[task];
    const Zone& zone = zones[zi];
    SparseRowMatrix G;
    Eigen::VectorXd h;
    zone_qp(zone, cons, G, h);
    const long nv = long(zone.verts.size());
    Eigen::VectorXd xz(3 * nv), mz(3 * nv);
    for (long a = 0; a < nv; ++a)
      for (int d = 0; d < 3; ++d) {
        xz[3 * a + d] = x(zone.verts[a], d);
        mz[3 * a + d] = vertex_mass[zone.verts[a]];
      }
    // The QP's own start: the constraints active in the previous round (none in the first).
    // The guess: those, this round's new constraints (found at the previous solution, which
    // violates them) and, in the first round, the hinted ones. A solve from the guess is kept
    // when its solution is strict (QPResult::strict: the same as from the own start, to the
    // bit), else the QP is solved again from its own start. A zone merged from a previous
    // zone whose solution was not strict is not guessed (it would most likely be solved
    // twice).
    // Both start from the factor of the largest previous zone's working set (in the zone's
    // numbering), updated in place; the guess falls back to its own start (its leading
    // members: zone.cons is in increasing order, the previous round's first) when its new
    // constraints make a coefficient non-positive.
    QPOptions own, guess;
    own.max_move_ratio = guess.max_move_ratio = kZoneMaxMoveRatio;
    own.keep_factor = guess.keep_factor = true;
    bool merged_strict = true;
    long from_zone = -1;  // the previous zone with the largest factor
    size_t from_size = 0;
    for (size_t r = 0; r < zone.cons.size(); ++r) {
      const long c = zone.cons[r];
      const bool hint_c = c < long(hint.size()) && hint[c];
      hinted[task] += hint_c;
      if (c < prev_count) {
        const long pz = previous->zone[c];
        merged_strict = merged_strict && previous->strict[pz];
        const auto& f = pz < long(previous->factors.size()) ? previous->factors[pz] : nullptr;
        if (f && f->rows.size() > from_size) from_zone = pz, from_size = f->rows.size();
      }
      if (c < prev_count ? previous->lambda[c] > 0 : false) own.warm_start.push_back(long(r));
      if (c < prev_count ? previous->lambda[c] > 0 : (previous || hint_c))
        guess.warm_start.push_back(long(r));
    }
    guess.warm_prefix = long(own.warm_start.size());
    WorkingSetFactor local;  // the previous factor, its rows in the zone's numbering
    if (from_zone >= 0) {
      const WorkingSetFactor& f = *previous->factors[from_zone];
      bool inside = true;
      for (long c : f.rows) {
        const auto it = std::lower_bound(zone.cons.begin(), zone.cons.end(), c);
        inside = inside && it != zone.cons.end() && *it == c;
        if (!inside) break;
        local.rows.push_back(long(it - zone.cons.begin()));
      }
      if (inside) {
        local.L = f.L;
        local.scale = f.scale;
        own.warm_factor = guess.warm_factor = &local;
      }
    }
    QPResult& r = results[task];
    if (!guess_starts || !merged_strict || guess.warm_start == own.warm_start) {
      r = solve_projection_qp(xz, mz, G, h, own);
    } else {
      r = solve_projection_qp(xz, mz, G, h, guess);
      guessed[task] = 1;
      if (verify_guess && !r.strict) {
        const QPResult first = r;
        r = solve_projection_qp(xz, mz, G, h, own);
        r.iterations += first.iterations;
        r.changes += first.changes;
        retried[task] = 1;
      }
    }
    if (!r.feasible || !r.converged) sol.failed[zi] = 1;
    sol.strict[zi] = r.strict;
    if (r.factor) {  // rows to constraint indices, for the next round
      for (long& row : r.factor->rows) row = zone.cons[row];
      sol.factors[zi] = std::move(r.factor);
    }
    if (!r.feasible) return;
    for (long a = 0; a < nv; ++a)
      for (int d = 0; d < 3; ++d) sol.z(zone.verts[a], d) = r.z[3 * a + d];
    for (size_t r_ = 0; r_ < zone.cons.size(); ++r_) sol.lambda[zone.cons[r_]] = r.lambda[r_];
    if (bound.start) {
      double step = 0, move = 0;
      for (long v : zone.verts) {
        step = std::max(step, (x.row(v) - bound.start->row(v)).norm());
        move = std::max(move, (sol.z.row(v) - x.row(v)).norm());
      }
      if (move > bound.factor * (step + bound.slack)) sol.failed[zi] = sol.bounded[zi] = 1;
    }
  });
  for (size_t k = 0; k < todo.size(); ++k) {
    ++sol.work.qps;
    sol.work.iterations += results[k].iterations;
    sol.work.changes += results[k].changes;
    sol.work.started += results[k].started;
    sol.work.hinted += hinted[k];
    sol.work.guessed += guessed[k];
    sol.work.retried += retried[k];
    sol.work.reused += results[k].reused;
  }
  return sol;
}

ZoneGradients impact_zones_backward(const Eigen::VectorXd& vertex_mass,
                                    const std::vector<ZoneConstraint>& cons, const Positions& z,
                                    const Eigen::VectorXd& lambda, const Positions& grad_z,
                                    bool use_qr) {
  const long n = z.rows(), I = long(cons.size());
  if (lambda.size() != I || grad_z.rows() != n || vertex_mass.size() != n)
    throw std::invalid_argument(
        "impact_zones_backward: expected lambda (I,), grad_z and mass "
        "matching z (n, 3)");
  ZoneGradients out;
  out.grad_x = grad_z;  // vertices outside every zone: z = x
  out.grad_normal.setZero(I, 3);
  out.grad_weights.setZero(I, 4);
  out.grad_h.setZero(I);
  std::vector<long> zone_of;
  std::vector<Zone> zones = zones_of(cons, n, zone_of);
  // The comparison (dense KKT on the same QPs, timed and unused) runs after every zone's QR,
  // only while its records are kept.
  const bool compare = use_qr && compare_backwards() && recording();
  struct Deferred {
    SparseRowMatrix G;
    Eigen::VectorXd h, z, mass, lambda, grad;
  };
  std::vector<Deferred> deferred;
  for (const Zone& zone : zones) {
    SparseRowMatrix G;
    Eigen::VectorXd h;
    zone_qp(zone, cons, G, h);
    const long nv = long(zone.verts.size()), m = long(zone.cons.size());
    Eigen::VectorXd zz(3 * nv), mz(3 * nv), gz(3 * nv), lz(m);
    for (long a = 0; a < nv; ++a)
      for (int d = 0; d < 3; ++d) {
        zz[3 * a + d] = z(zone.verts[a], d);
        mz[3 * a + d] = vertex_mass[zone.verts[a]];
        gz[3 * a + d] = grad_z(zone.verts[a], d);
      }
    for (long r = 0; r < m; ++r) lz[r] = lambda[zone.cons[r]];
    const ProjectionAdjoint adj =
        use_qr ? qr_backward(mz, G, lz, gz) : kkt_backward(mz, G, h, zz, lz, gz);
    if (compare) deferred.push_back({G, h, zz, mz, lz, gz});
    for (long a = 0; a < nv; ++a)
      for (int d = 0; d < 3; ++d) out.grad_x(zone.verts[a], d) = mz[3 * a + d] * adj.d_z[3 * a + d];
    // dL/dG_{r, vertex k} = -mu_r z_k + lambda_eff_r d_z_k, then chain to n and w.
    for (long r = 0; r < m; ++r) {
      const long i = zone.cons[r];
      if (adj.mu[r] == 0 && adj.lambda_eff[r] == 0) continue;
      const ZoneConstraint& c = cons[i];
      out.grad_h[i] = -adj.mu[r];
      for (int k = 0; k < 4; ++k) {
        if (c.verts[k] < 0) continue;
        const long a = local_of(zone, c.verts[k]);
        const Vec3 dG =
            -adj.mu[r] * zz.segment<3>(3 * a) + adj.lambda_eff[r] * adj.d_z.segment<3>(3 * a);
        out.grad_weights(i, k) = c.normal.dot(dG);
        out.grad_normal.row(i) += c.weights[k] * dG.transpose();
      }
    }
  }
  for (const Deferred& q : deferred) {
    const long nn = q.z.size(), m = q.h.size();
    if (nn + m <= kCompareMaxSize)
      kkt_backward(q.mass, q.G, q.h, q.z, q.lambda, q.grad);
    else
      record_backward({BackwardKind::KKT, nn + m, nn, std::numeric_limits<double>::quiet_NaN()});
  }
  if (compare) pair_last_records(long(deferred.size()));
  return out;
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
    to.qps += w.qps, to.iterations += w.iterations, to.changes += w.changes;
    to.kept += w.kept, to.started += w.started, to.hinted += w.hinted;
    to.guessed += w.guessed, to.retried += w.retried, to.reused += w.reused;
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
