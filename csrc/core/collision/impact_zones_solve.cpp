// The zones' QPs of one detection round (impact_zones.h, solve_impact_zones): the zones kept from
// the previous round, the starts of the others' QPs and their solves as parallel tasks.
#include <algorithm>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/collision/impact_zones_internal.h"

namespace diffcloth::collision {

namespace {

using detail::Zone;
using detail::zone_qp;
using detail::zones_of;

// Zones holding fewer constraints than this in all are solved in the calling thread.
constexpr long kParallelZoneConstraints = 256;

}  // namespace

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

}  // namespace diffcloth::collision
