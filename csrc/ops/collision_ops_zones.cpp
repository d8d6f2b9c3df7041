// Torch ops of the impact-zone response (namespace diffcloth; helpers in collision_ops.h).
//
//  impact_projection(x, mass, verts, normal, weights, h, active=None, use_qr=True) -> (z, lam)
//      x (n, 3), mass (n,), verts (I, 4) int64 cloth indices or -1 (fixed vertex, folded into h),
//      normal (I, 3), weights (I, 4), h (I,): per zone of impacts sharing vertices,
//      min 1/2 |z - x|_W^2 s.t. sum_k w_k n . z_k + h >= 0. z (n, 3), lam (I,). Optional
//      active (I,) bool: impacts expected to be active (e.g. lam > 0 from collide), where the
//      QPs start; the solution does not depend on it. use_qr picks the backward (QR or dense
//      KKT) of its autograd formula and does not change the result.
//  impact_projection_backward(grad_z, mass, verts, normal, weights, h, z, lam, use_qr)
//      -> (grad_x (n, 3), grad_normal (I, 3), grad_weights (I, 4), grad_h (I,)).
//  collide(x_start, x_end, faces, edges, mass, obs_start, obs_end, obs_faces, obs_edges,
//          self_collision, thickness, max_iterations, arcsim_rules=0, hint=None, guess=True,
//          reuse_trees=True, aliases=None) -> Tensor[]
//      Cloth x_start, x_end (n, 3), faces (F, 3), edges (E, 2), mass (n,) per vertex (kg);
//      obstacle obs_start, obs_end (no, 3), obs_faces, obs_edges (may be empty). Runs
//      detection -> impact zones -> QPs until no impact remains (or the rigid fallback).
//      The outputs, in the order collide_fields() names them: z (n, 3). Per impact (I): kind
//      int64 (0 VF, 1 EE); verts (I, 4) int64 global (cloth < n <= obstacle n + j); t, normal
//      (I, 3), weights (I, 4), bary (I, 2), flags as for ccd; impact_x_end (I, 4, 3) end
//      positions of the motion it was found on; iteration (I,) int64 (-1: found during the
//      fallback); lam (I,); in_qp (I,) bool; frozen (n,) bool (vertices kept at x_start by the
//      fallback); status int64, one value per field of DC_COLLIDE_STATUS (below); timing (2,)
//      float64 seconds = (detection, response); rounds (R, fields of DC_COLLIDE_ROUND)
//      float64, one row per detection round, the rigid fallback as round -1; work (R, fields
//      of DC_ZONE_WORK) int64, the QP work of each round; settled (I,) bool: active (lam > 0)
//      in a zone whose QP solution is strict, the rows to pass as the next step's hint.
//      arcsim_rules: bit 0, a round keeps only the impacts that share no cloth vertex with an
//      earlier one (by time of impact); bit 1, ArcSim's narrow phase (continuous_collision_arcsim:
//      only pairs that meet). hint (K, 5) int64, optional: rows (kind, verts) of impacts expected
//      to be active (the previous step's with lam > 0), where the first round's QPs start; z and
//      lam do not depend on it, only the work. guess: QPs are first solved from a guessed
//      start (the hint; a merged zone's new impacts) and keep that solution only when it is
//      strict (the same to the bit); false solves each from its own start, for comparison.
//      reuse_trees: the broad phase's trees kept from the previous call on this thread (an
//      obstacle that did not move keeps its trees, one that moved has them refitted, a new
//      mesh builds them); false builds them anew, the same impacts. aliases None or (n,)
//      int64: each cloth vertex's representative, the collision aliases of a seam
//      (core/aliases.h): cloth pairs sharing one are skipped. Zones and detection run on
//      torch's intra-op threads; the results do not depend on their number. Not
//      differentiable by itself.
//  collide_batch(x_start, x_end, faces, edges, mass, obs_start, obs_end, obs_faces, obs_edges,
//                self_collision, thickness, max_iterations, arcsim_rules, hints, guess,
//                reuse_trees, aliases) -> (Tensor[] outputs, str[] errors)
//      collide for B scenes of one cloth and obstacle mesh: x_start, x_end (B, n, 3), mass
//      (B, n), obs_start, obs_end (B, no, 3); max_iterations int[B]; hints and aliases B
//      entries each (None or as for collide). The scenes run in parallel on torch's threads,
//      each scene's detection and zones serial, so that each scene's outputs are collide's on
//      its rows bit for bit: outputs[18 b : 18 b + 18] in collide_fields() order. A scene
//      whose input is invalid is a ValueError naming it; one whose response fails otherwise
//      has its message in errors[b] ("" when it succeeded) and empty outputs, and the others
//      go on.
//  collide_fields() -> str[]: the names of collide's outputs, in order.
//  collide_row_fields() -> (str[], str[], str[]): the names of the values of status, and of
//      the columns of rounds and work, in order.
#include <torch/library.h>

#include <algorithm>
#include <optional>
#include <stdexcept>
#include <string>
#include <tuple>
#include <vector>

#include "core/collision/impact_zones.h"
#include "ops/collision_ops.h"
#include "ops/torch_parallel.h"

namespace diffcloth::ops {

using namespace diffcloth::collision;
using at::Tensor;

namespace {

// The names of collide's outputs, in order (diffcloth/_collision_ops.py: CollideResult).
const std::vector<std::string> kCollideFields = {
    "z",         "kind", "verts", "t",      "normal", "weights", "bary",   "flags", "impact_x_end",
    "iteration", "lam",  "in_qp", "frozen", "status", "timing",  "rounds", "work",  "settled"};

// The rows of collide's `status` (one value per field) and `rounds` (one row per detection
// round), declared once: X(name, value, doc), `value` read from `st` (CollisionStatus) or `cr`
// (CollisionRound). Python reads them by name (diffcloth/_collision_status.py); the columns
// of `work` are DC_ZONE_WORK (core/collision/impact_zones.h).
#define DC_COLLIDE_STATUS(X)                                                      \
  X(iterations, st.iterations, "detection-and-solve rounds")                      \
  X(impacts, st.impacts, "impacts found in all rounds")                           \
  X(zones, st.zones, "impact zones at the end")                                   \
  X(converged, st.converged, "the last detection found no impact")                \
  X(fallback, st.fallback, "some zone fell back to a rigid zone")                 \
  X(fallback_zones, st.fallback_zones, "zones of the rigid fallback")             \
  X(bounded_zones, st.bounded_zones, "zones whose solution broke the move bound") \
  X(obstacle_trees, st.obstacle_trees, "0 built, 1 refitted, 2 kept as they were")
#define DC_COLLIDE_ROUND(X)                                                           \
  X(round, cr.round, "the round, -1 for the rigid fallback")                          \
  X(impacts, cr.impacts, "impacts found by its detection")                            \
  X(zones, cr.zones, "impact zones solved after it")                                  \
  X(detection_seconds, cr.detection_seconds, "its broad and narrow phase, wall time") \
  X(response_seconds, cr.response_seconds, "its zones and QPs, wall time")

#define DC_ROW_NAME(name, value, doc) #name,
#define DC_WORK_NAME(name, doc) #name,
const std::vector<std::string> kStatusFields = {DC_COLLIDE_STATUS(DC_ROW_NAME)};
const std::vector<std::string> kRoundFields = {DC_COLLIDE_ROUND(DC_ROW_NAME)};
const std::vector<std::string> kWorkFields = {DC_ZONE_WORK(DC_WORK_NAME)};
#undef DC_ROW_NAME
#undef DC_WORK_NAME

std::vector<ZoneConstraint> zone_constraints(const Tensor& verts, const Tensor& normal,
                                             const Tensor& weights, const Tensor& h, long n) {
  const auto V = to_indices<4>(verts, "verts");
  const long I = V.rows();
  check_f64(normal, "normal");
  check_f64(weights, "weights");
  check_f64(h, "h");
  TORCH_CHECK_VALUE(normal.dim() == 2 && normal.size(0) == I && normal.size(1) == 3,
                    "normal: expected shape (", I, ", 3), got ", normal.sizes());
  TORCH_CHECK_VALUE(weights.dim() == 2 && weights.size(0) == I && weights.size(1) == 4,
                    "weights: expected shape (", I, ", 4), got ", weights.sizes());
  TORCH_CHECK_VALUE(h.dim() == 1 && h.size(0) == I, "h: expected shape (", I, ",), got ",
                    h.sizes());
  check_finite(normal, "normal");
  check_finite(weights, "weights");
  check_finite(h, "h");
  Tensor nc = normal.contiguous(), wc = weights.contiguous(), hc = h.contiguous();
  const double* pn = nc.data_ptr<double>();
  const double* pw = wc.data_ptr<double>();
  const double* ph = hc.data_ptr<double>();
  std::vector<ZoneConstraint> cons(I);
  for (long i = 0; i < I; ++i) {
    bool any = false;
    for (int k = 0; k < 4; ++k) {
      TORCH_CHECK_VALUE(V(i, k) >= -1 && V(i, k) < n, "verts: expected indices in [-1, ", n,
                        "), got ", V(i, k), " at (", i, ", ", k, ")");
      cons[i].verts[k] = V(i, k);
      cons[i].weights[k] = pw[4 * i + k];
      any = any || V(i, k) >= 0;
    }
    TORCH_CHECK_VALUE(any, "verts: impact ", i, " has no cloth vertex");
    cons[i].normal = Vec3(pn[3 * i], pn[3 * i + 1], pn[3 * i + 2]);
    cons[i].h = ph[i];
  }
  return cons;
}

std::tuple<Tensor, Tensor> impact_projection(const Tensor& x, const Tensor& mass,
                                             const Tensor& verts, const Tensor& normal,
                                             const Tensor& weights, const Tensor& h,
                                             const std::optional<Tensor>& active,
                                             bool /*use_qr: the backward's*/) {
  const Positions X = to_positions(x, "x");
  const Eigen::VectorXd M = vertex_masses(mass, X.rows());
  const auto cons = zone_constraints(verts, normal, weights, h, X.rows());
  std::vector<char> hint;
  if (active.has_value() && active->defined()) {
    TORCH_CHECK_VALUE(active->dim() == 1 && active->size(0) == long(cons.size()) &&
                          active->scalar_type() == at::kBool,
                      "active: expected a bool tensor of shape (", cons.size(), ",), got ",
                      active->scalar_type(), " ", active->sizes());
    const Tensor a = active->contiguous();
    const bool* p = a.data_ptr<bool>();
    hint.assign(p, p + cons.size());
  }
  // The hint is trusted: the rebuild's forward values are replaced by collide's.
  const ZoneSolution sol =
      solve_impact_zones(X, M, cons, nullptr, hint, {}, torch_parallel_for(), false);
  for (size_t zi = 0; zi < sol.failed.size(); ++zi)
    TORCH_CHECK_VALUE(!sol.failed[zi], "impact_projection: the QP of impact zone ", zi,
                      " is infeasible or did not converge");
  return {positions_tensor(sol.z), to_tensor(sol.lambda)};
}

std::tuple<Tensor, Tensor, Tensor, Tensor> impact_projection_backward(
    const Tensor& grad_z, const Tensor& mass, const Tensor& verts, const Tensor& normal,
    const Tensor& weights, const Tensor& h, const Tensor& z, const Tensor& lam, bool use_qr) {
  const Positions Z = to_positions(z, "z");
  const Positions GZ = to_positions(grad_z, "grad_z");
  TORCH_CHECK_VALUE(GZ.rows() == Z.rows(), "grad_z: expected ", Z.rows(), " rows, got ", GZ.rows());
  const Eigen::VectorXd M = vertex_masses(mass, Z.rows());
  const auto cons = zone_constraints(verts, normal, weights, h, Z.rows());
  check_f64(lam, "lam");
  TORCH_CHECK_VALUE(lam.dim() == 1 && lam.size(0) == long(cons.size()), "lam: expected shape (",
                    cons.size(), ",), got ", lam.sizes());
  const ZoneGradients g = impact_zones_backward(M, cons, Z, to_vector(lam), GZ, use_qr);
  const long I = long(cons.size());
  Tensor gn = at::empty({I, 3}, at::dtype(at::kDouble));
  Tensor gw = at::empty({I, 4}, at::dtype(at::kDouble));
  std::copy(g.grad_normal.data(), g.grad_normal.data() + 3 * I, gn.data_ptr<double>());
  std::copy(g.grad_weights.data(), g.grad_weights.data() + 4 * I, gw.data_ptr<double>());
  return {positions_tensor(g.grad_x), gn, gw, to_tensor(g.grad_h)};
}

// collide's options, but for the hint (the shared part of collide and collide_batch).
CollisionOptions collide_options(bool self_collision, double thickness, int64_t max_iterations,
                                 int64_t arcsim_rules, bool guess, bool reuse_trees) {
  TORCH_CHECK_VALUE(thickness >= 0 && std::isfinite(thickness),
                    "thickness: expected a finite value >= 0, got ", thickness);
  TORCH_CHECK_VALUE(max_iterations >= 1, "max_iterations: expected >= 1, got ", max_iterations);
  CollisionOptions opt;
  opt.self_collision = self_collision;
  opt.thickness = thickness;
  opt.max_iterations = int(max_iterations);
  opt.independent_impacts = (arcsim_rules & 1) != 0;
  opt.arcsim_narrow_phase = (arcsim_rules & 2) != 0;
  opt.pfor = torch_parallel_for();
  opt.guess_starts = guess;
  opt.reuse_trees = reuse_trees;
  return opt;
}

// The hint's rows (kind, verts), sorted.
std::vector<ContactKey> hint_rows(const Tensor& hint) {
  const auto K = to_indices<5>(hint, "hint");
  std::vector<ContactKey> rows(K.rows());
  for (long i = 0; i < K.rows(); ++i)
    for (int k = 0; k < 5; ++k) rows[i][k] = K(i, k);
  std::sort(rows.begin(), rows.end());
  return rows;
}

// collide's outputs (kCollideFields) of the result `res` for n cloth vertices.
std::vector<Tensor> collide_outputs(const CollisionResult& res, long n) {
  const long I = long(res.impacts.size());
  auto L = at::dtype(at::kLong);
  auto D = at::dtype(at::kDouble);
  Tensor kind = at::empty({I}, L), verts = at::empty({I, 4}, L), t = at::empty({I}, D);
  Tensor nrm = at::empty({I, 3}, D), w = at::empty({I, 4}, D), bary = at::empty({I, 2}, D);
  Tensor flags = at::empty({I}, L), xe = at::empty({I, 4, 3}, D), iter = at::empty({I}, L);
  Tensor in_qp = at::empty({I}, at::dtype(at::kBool));
  Tensor settled = at::empty({I}, at::dtype(at::kBool));
  Tensor frozen = at::empty({n}, at::dtype(at::kBool));
  for (long i = 0; i < I; ++i) {
    const Impact& imp = res.impacts[i];
    kind[i] = int64_t(imp.kind);
    t[i] = imp.t;
    flags[i] = imp.flags;
    iter[i] = imp.iteration;
    in_qp[i] = bool(res.in_qp[i]);
    settled[i] = bool(res.settled[i]);
    auto pv = verts.data_ptr<int64_t>() + 4 * i;
    auto pw = w.data_ptr<double>() + 4 * i;
    auto px = xe.data_ptr<double>() + 12 * i;
    for (int k = 0; k < 4; ++k) {
      pv[k] = imp.verts[k];
      pw[k] = imp.weights[k];
      for (int d = 0; d < 3; ++d) px[3 * k + d] = imp.x_end[k][d];
    }
    for (int d = 0; d < 3; ++d) nrm.data_ptr<double>()[3 * i + d] = imp.normal[d];
    bary.data_ptr<double>()[2 * i] = imp.bary[0];
    bary.data_ptr<double>()[2 * i + 1] = imp.bary[1];
  }
  for (long v = 0; v < n; ++v) frozen.data_ptr<bool>()[v] = bool(res.frozen[v]);
  const CollisionStatus& st = res.status;
  std::vector<int64_t> status_row;
#define DC_STATUS_VALUE(name, value, doc) status_row.push_back(int64_t(value));
  DC_COLLIDE_STATUS(DC_STATUS_VALUE)
#undef DC_STATUS_VALUE
  Tensor status = at::tensor(status_row, L);
  Tensor timing = at::tensor(std::vector<double>{st.detection_seconds, st.response_seconds}, D);
  const long R = long(res.rounds.size());
  Tensor rounds = at::empty({R, long(kRoundFields.size())}, D);
  Tensor work = at::empty({R, long(kWorkFields.size())}, L);
  for (long r = 0; r < R; ++r) {
    const CollisionRound& cr = res.rounds[r];
    double* row = rounds.data_ptr<double>() + rounds.size(1) * r;
#define DC_ROUND_VALUE(name, value, doc) *row++ = double(value);
    DC_COLLIDE_ROUND(DC_ROUND_VALUE)
#undef DC_ROUND_VALUE
    int64_t* wrow = work.data_ptr<int64_t>() + work.size(1) * r;
#define DC_WORK_VALUE(name, doc) *wrow++ = cr.work.name;
    DC_ZONE_WORK(DC_WORK_VALUE)
#undef DC_WORK_VALUE
  }
  std::vector<Tensor> out = {
      positions_tensor(res.z), kind,  verts,  t,      nrm,    w,      bary, flags,  xe, iter,
      to_tensor(res.lambda),   in_qp, frozen, status, timing, rounds, work, settled};
  TORCH_INTERNAL_ASSERT(out.size() == kCollideFields.size());
  return out;
}

std::vector<Tensor> collide(const Tensor& x_start, const Tensor& x_end, const Tensor& faces,
                            const Tensor& edges, const Tensor& mass, const Tensor& obs_start,
                            const Tensor& obs_end, const Tensor& obs_faces, const Tensor& obs_edges,
                            bool self_collision, double thickness, int64_t max_iterations,
                            int64_t arcsim_rules, const std::optional<Tensor>& hint, bool guess,
                            bool reuse_trees, const std::optional<Tensor>& aliases) {
  SurfaceMesh cloth{to_positions(x_start, "x_start"), to_positions(x_end, "x_end"),
                    to_indices<3>(faces, "faces"), to_indices<2>(edges, "edges")};
  const long n = cloth.start.rows();
  TORCH_CHECK_VALUE(cloth.end.rows() == n, "x_end: expected shape (", n, ", 3), got ",
                    x_end.sizes());
  SurfaceMesh obstacle{to_positions(obs_start, "obs_start"), to_positions(obs_end, "obs_end"),
                       to_indices<3>(obs_faces, "obs_faces"),
                       to_indices<2>(obs_edges, "obs_edges")};
  TORCH_CHECK_VALUE(obstacle.end.rows() == obstacle.start.rows(), "obs_end: expected shape (",
                    obstacle.start.rows(), ", 3), got ", obs_end.sizes());
  const Eigen::VectorXd M = vertex_masses(mass, n);
  CollisionOptions opt =
      collide_options(self_collision, thickness, max_iterations, arcsim_rules, guess, reuse_trees);
  opt.aliases = to_aliases(aliases, n, "collide");
  if (hint.has_value() && hint->defined()) opt.active_hint = hint_rows(*hint);
  CollisionResult res;
  try {
    res = resolve_collisions(cloth, M, obstacle, opt);
  } catch (const std::invalid_argument& e) {
    TORCH_CHECK_VALUE(false, "collide: ", e.what());
  }
  return collide_outputs(res, n);
}

// collide for B scenes of one cloth and obstacle mesh, in parallel on torch's threads (each
// scene's own detection and zones serial): scene b's outputs are collide's on row b of the
// batched inputs, as outputs[18 b : 18 b + 18]. A scene whose response fails (other than by
// its input) gets its message in errors[b] (else "") and empty outputs; the others go on.
std::tuple<std::vector<Tensor>, std::vector<std::string>> collide_batch(
    const Tensor& x_start, const Tensor& x_end, const Tensor& faces, const Tensor& edges,
    const Tensor& mass, const Tensor& obs_start, const Tensor& obs_end, const Tensor& obs_faces,
    const Tensor& obs_edges, bool self_collision, double thickness,
    std::vector<int64_t> max_iterations, int64_t arcsim_rules,
    const c10::List<std::optional<Tensor>>& hints, bool guess, bool reuse_trees,
    const c10::List<std::optional<Tensor>>& aliases) {
  const char* op = "collide_batch";
  check_f64(x_start, "x_start");
  TORCH_CHECK_VALUE(x_start.dim() == 3 && x_start.size(0) >= 1 && x_start.size(2) == 3, op,
                    ": x_start: expected shape (B, n, 3) with B >= 1, got ", x_start.sizes());
  const int64_t B = x_start.size(0), n = x_start.size(1);
  const int64_t O = obs_start.dim() == 3 ? obs_start.size(1) : -1;
  auto batched = [&](const Tensor& t, const char* name, int64_t rows) {
    check_f64(t, name);
    TORCH_CHECK_VALUE(t.dim() == 3 && t.size(0) == B && t.size(1) == rows && t.size(2) == 3, op,
                      ": ", name, ": expected shape (", B, ", ", rows, ", 3), got ", t.sizes());
    check_finite(t, name);
    return t.contiguous();
  };
  const Tensor xs = batched(x_start, "x_start", n), xe = batched(x_end, "x_end", n);
  TORCH_CHECK_VALUE(O >= 0, op, ": obs_start: expected shape (", B, ", O, 3), got ",
                    obs_start.sizes());
  const Tensor os = batched(obs_start, "obs_start", O), oe = batched(obs_end, "obs_end", O);
  check_f64(mass, "mass");
  TORCH_CHECK_VALUE(mass.dim() == 2 && mass.size(0) == B && mass.size(1) == n, op,
                    ": mass: expected shape (", B, ", ", n, "), got ", mass.sizes());
  check_finite(mass, "mass");
  TORCH_CHECK_VALUE(mass.numel() == 0 || min_value(mass) > 0, op,
                    ": mass: expected positive entries, got minimum ", min_value(mass));
  const Tensor ms = mass.contiguous();
  TORCH_CHECK_VALUE(int64_t(max_iterations.size()) == B, op, ": max_iterations: expected ", B,
                    " values, got ", max_iterations.size());
  TORCH_CHECK_VALUE(int64_t(hints.size()) == B && int64_t(aliases.size()) == B, op,
                    ": hints and aliases: expected ", B, " entries each, got ", hints.size(),
                    " and ", aliases.size());
  const auto F = to_indices<3>(faces, "faces");
  const auto E = to_indices<2>(edges, "edges");
  const auto OF = to_indices<3>(obs_faces, "obs_faces");
  const auto OE = to_indices<2>(obs_edges, "obs_edges");
  std::vector<CollisionOptions> options(B);
  for (int64_t b = 0; b < B; ++b) {
    const std::string scene = std::string(op) + ": scene " + std::to_string(b);
    std::vector<int64_t> scene_aliases = to_aliases(aliases.get(b), n, scene.c_str());
    try {
      options[b] = collide_options(self_collision, thickness, max_iterations[b], arcsim_rules,
                                   guess, reuse_trees);
      const std::optional<Tensor> h = hints.get(b);
      if (h.has_value() && h->defined()) options[b].active_hint = hint_rows(*h);
    } catch (const c10::TypeError& e) {
      TORCH_CHECK_TYPE(false, scene, ": ", e.what_without_backtrace());
    } catch (const c10::Error& e) {
      TORCH_CHECK_VALUE(false, scene, ": ", e.what_without_backtrace());
    }
    options[b].aliases = std::move(scene_aliases);
    options[b].pfor = serial_loop;  // the scenes are the parallel tasks
  }
  const double *pxs = xs.data_ptr<double>(), *pxe = xe.data_ptr<double>();
  const double *pos = os.data_ptr<double>(), *poe = oe.data_ptr<double>();
  const double* pm = ms.data_ptr<double>();
  using Rows = Eigen::Map<const Positions>;
  std::vector<std::vector<Tensor>> outputs(B);
  std::vector<std::string> errors(B), invalid(B);
  run_tasks(torch_parallel_for(), B, [&](int64_t b) {
    try {
      const SurfaceMesh cloth{Rows(pxs + 3 * n * b, n, 3), Rows(pxe + 3 * n * b, n, 3), F, E};
      const SurfaceMesh obstacle{Rows(pos + 3 * O * b, O, 3), Rows(poe + 3 * O * b, O, 3), OF, OE};
      const Eigen::VectorXd M = Eigen::Map<const Eigen::VectorXd>(pm + n * b, n);
      outputs[b] = collide_outputs(resolve_collisions(cloth, M, obstacle, options[b]), n);
    } catch (const std::invalid_argument& e) {
      invalid[b] = e.what();
    } catch (const std::exception& e) {
      errors[b] = e.what();
    }
  });
  std::vector<Tensor> flat;
  flat.reserve(B * kCollideFields.size());
  for (int64_t b = 0; b < B; ++b) {
    TORCH_CHECK_VALUE(invalid[b].empty(), op, ": scene ", b, ": ", invalid[b]);
    if (!errors[b].empty())
      for (size_t k = 0; k < kCollideFields.size(); ++k) flat.push_back(at::empty({0}));
    else
      for (Tensor& t : outputs[b]) flat.push_back(std::move(t));
  }
  return {flat, errors};
}

std::vector<std::string> collide_fields() { return kCollideFields; }

std::tuple<std::vector<std::string>, std::vector<std::string>, std::vector<std::string>>
collide_row_fields() {
  return {kStatusFields, kRoundFields, kWorkFields};
}

}  // namespace

// The impact-zone ops; impact_projection has an autograd formula, collide none.
TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  m.def(
      "collide(Tensor x_start, Tensor x_end, Tensor faces, Tensor edges, Tensor mass, "
      "Tensor obs_start, Tensor obs_end, Tensor obs_faces, Tensor obs_edges, "
      "bool self_collision, float thickness, int max_iterations, "
      "int arcsim_rules=0, Tensor? hint=None, bool guess=True, bool reuse_trees=True, "
      "Tensor? aliases=None) -> Tensor[]",
      cpu_kernel(&collide));
  m.def(
      "collide_batch(Tensor x_start, Tensor x_end, Tensor faces, Tensor edges, Tensor mass, "
      "Tensor obs_start, Tensor obs_end, Tensor obs_faces, Tensor obs_edges, "
      "bool self_collision, float thickness, int[] max_iterations, int arcsim_rules, "
      "Tensor?[] hints, bool guess, bool reuse_trees, Tensor?[] aliases) "
      "-> (Tensor[] outputs, str[] errors)",
      cpu_kernel(&collide_batch));
  m.def("collide_fields() -> str[]", &collide_fields);
  m.def("collide_row_fields() -> (str[], str[], str[])", &collide_row_fields);
  m.def(
      "impact_projection(Tensor x, Tensor mass, Tensor verts, Tensor normal, Tensor weights, "
      "Tensor h, Tensor? active=None, bool use_qr=True) -> (Tensor z, Tensor lam)",
      cpu_kernel(&impact_projection));
  m.def(
      "impact_projection_backward(Tensor grad_z, Tensor mass, Tensor verts, Tensor normal, "
      "Tensor weights, Tensor h, Tensor z, Tensor lam, bool use_qr) -> (Tensor grad_x, "
      "Tensor grad_normal, Tensor grad_weights, Tensor grad_h)",
      cpu_kernel(&impact_projection_backward));
}

}  // namespace diffcloth::ops
