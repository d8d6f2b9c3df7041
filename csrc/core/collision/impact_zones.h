// Impact zones (Liang, Lin, Koltun 2019, sec. 3.3): impacts sharing cloth vertices form zones;
// each zone solves
//     min_z 1/2 (z - x)^T W (z - x)  s.t.  sum_k w_k n . z_k + h >= 0 for each of its impacts
// (obstacle vertices fixed: their terms are in h, h = sum_obs w_k n . x_k - thickness).
// resolve_collisions loops detect -> zones -> QPs -> detect, merging zones, until no impact is
// left or the iteration limit; unresolved or failed zones then fall back to rigid zones that
// keep their start-of-step positions (zero velocity), growing until detection is clean. The
// outcome is reported in CollisionStatus, never by aborting.
#pragma once

#include <memory>
#include <vector>

#include "core/collision/detection.h"
#include "core/collision/qp.h"
#include "core/collision/qr_backward.h"
#include "core/parallel.h"

namespace diffcloth::collision {

struct ZoneConstraint {
  std::array<long, 4> verts;  // cloth vertex index, or -1 for an obstacle vertex
  Vec3 normal;
  std::array<double, 4> weights;
  double h;
};

// A zone whose exact projection would move its vertices (mass-weighted) by more than this
// many times its deepest violation counts as failed, and falls back to a rigid zone: its
// impacts nearly contradict each other (a vertex pinched between surfaces closer than the
// thickness), and an exact answer would throw the cloth metres away.
constexpr double kZoneMaxMoveRatio = 1e4;

// The work of the zones' QPs (sums over zones), declared once: X(name, doc). The fields of
// ZoneWork, and the columns of the collide op's `work` rows (diffcloth QPWork, by name).
#define DC_ZONE_WORK(X)                                                            \
  X(qps, "QPs solved")                                                             \
  X(iterations, "outer iterations of their active-set method")                     \
  X(changes, "constraints that entered or left a working set one at a time")       \
  X(kept, "zones unchanged since the previous round: solution kept, no QP")        \
  X(started, "constraints the QPs started from (warm starts)")                     \
  X(hinted, "constraints with the hint set, in the zones solved")                  \
  X(guessed, "QPs solved first from a guessed start (new and hinted constraints)") \
  X(retried, "of those, solved again from their own start (not strict)")           \
  X(reused, "constraints started from a previous round's factor (not factored)")

struct ZoneWork {
#define DC_ZONE_WORK_FIELD(name, doc) long name = 0;
  DC_ZONE_WORK(DC_ZONE_WORK_FIELD)
#undef DC_ZONE_WORK_FIELD
};

struct ZoneSolution {
  Positions z;
  Eigen::VectorXd lambda;  // (I,)
  std::vector<long> zone;  // zone id of each constraint
  long zones = 0;
  std::vector<char> failed;   // per zone: infeasible, not converged, or over the move bound
  std::vector<char> bounded;  // per zone: its solution moved a vertex past the move bound
  std::vector<char> strict;   // per zone: its solution is strict (QPResult::strict)
  // per zone: the factor of its QP's final working set (rows: constraint indices), for the
  // zones of the next round that contain it (null for a zone without a QP or working set)
  std::vector<std::shared_ptr<const WorkingSetFactor>> factors;
  ZoneWork work;
};

// The move bound of a zone (no catapults): the response may move a zone's vertices from their
// end positions by at most `factor` times (the largest motion of the zone's vertices over the
// step + `slack`), with slack = 2 thickness + the largest obstacle motion. A rigid zone kept at
// the start stays within it; a solution past it injects motion that no constraint needs
// (nearly contradicting impacts), and the zone counts as failed.
struct MoveBound {
  const Positions* start = nullptr;  // the cloth at the start of the step; null: no bound
  double slack = 0;
  double factor = 2;
};

// Connected components of the constraints over shared cloth vertices.
std::vector<long> impact_zone_ids(const std::vector<ZoneConstraint>& cons, long n, long& zones);

// x (n, 3), vertex_mass (n,) > 0. Vertices in no constraint keep z = x.
// `previous`: the solution for a prefix of `cons` (the previous detection round, same x). A
// zone made of exactly one previous zone's constraints keeps that solution; the QP of any
// other zone starts from the constraints that were active in the previous round (its own
// start), the largest previous zone's final working set taken from its factor, updated in
// place (ZoneSolution::factors, QPOptions::warm_factor), not factored again. `hint` (per
// constraint, or empty): constraints expected to be active (e.g. the previous step's). A zone's QP
// is first solved from a guess (its own start, the new constraints of a merged zone, the hinted
// ones in the first round); with `verify_guess` the result is kept only when it is strict
// (QPResult::strict), else the QP is solved again from its own start, so that neither the hint nor
// the guess changes z or lambda, only the work. The zones are independent QPs, solved as tasks of
// `pfor` (largest first); the result does not depend on the threads. `guess_starts` false: every QP
// from its own start.
ZoneSolution solve_impact_zones(const Positions& x, const Eigen::VectorXd& vertex_mass,
                                const std::vector<ZoneConstraint>& cons,
                                const ZoneSolution* previous = nullptr,
                                const std::vector<char>& hint = {}, const MoveBound& bound = {},
                                const ParallelFor& pfor = serial_loop, bool verify_guess = true,
                                bool guess_starts = true);

struct ZoneGradients {
  Positions grad_x;                                                        // (n, 3)
  Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor> grad_normal;   // (I, 3)
  Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor> grad_weights;  // (I, 4)
  Eigen::VectorXd grad_h;                                                  // (I,)
};

// Backward of solve_impact_zones per zone, by QR (use_qr) or the dense KKT baseline.
ZoneGradients impact_zones_backward(const Eigen::VectorXd& vertex_mass,
                                    const std::vector<ZoneConstraint>& cons, const Positions& z,
                                    const Eigen::VectorXd& lambda, const Positions& grad_z,
                                    bool use_qr);

// An impact's identity from one step to the next: its kind (PairKind) and its four global
// vertex indices, in the order detection gives them (fixed by the primitives).
using ContactKey = std::array<long, 5>;
ContactKey contact_key(const Impact& impact);

struct CollisionOptions {
  bool self_collision = true;
  double thickness = 1e-4;
  int max_iterations = 30;
  // ArcSim's rule: each round keeps, in order of time of impact, only the impacts that share
  // no cloth vertex with an earlier kept one (collision.cpp, independent_impacts); the others
  // are found again in a later round if the projection has not resolved them.
  bool independent_impacts = false;
  bool arcsim_narrow_phase = false;  // see continuous_collision_arcsim
  // Sorted keys of impacts expected to be active (the previous step's active ones): the QPs
  // of the first round start from the impacts among them. Changes only the work.
  std::vector<ContactKey> active_hint;
  // QPs solved first from a guessed start (merged zones' new impacts, the hint), kept when
  // strict (see solve_impact_zones); false: every QP from its own start (the same result).
  bool guess_starts = true;
  ParallelFor pfor = serial_loop;  // runs the detection's and the zones' tasks
  // The broad phase's trees kept from the previous call (CollisionDetector::Trees); false
  // builds them anew (the same impacts).
  bool reuse_trees = true;
  // Collision aliases (detection.h): each cloth vertex's representative, or empty (none).
  std::vector<int64_t> aliases;
};

struct CollisionStatus {
  int iterations = 0;      // detection-and-solve rounds
  long impacts = 0;        // impacts found in all rounds
  long zones = 0;          // impact zones at the end
  bool converged = false;  // the last detection found no impact
  bool fallback = false;   // some zone fell back to a rigid (start-of-step) zone
  long fallback_zones = 0;
  long bounded_zones = 0;        // zones whose solution broke the move bound (then rigid)
  double detection_seconds = 0;  // broad + narrow phase, all rounds
  double response_seconds = 0;   // impact zones and QPs, the rigid fallback
  ZoneWork work;                 // of all rounds' QPs
  TreeFit obstacle_trees = TreeFit::Built;  // how the obstacle's trees were met
};

// One detection-and-response round of resolve_collisions (the last round of a clean step only
// detects; the fallback's rounds are one record, round -1).
struct CollisionRound {
  int round = 0;
  long impacts = 0;  // impacts found by this round's detection
  long zones = 0;    // impact zones solved after it (0 for a detection-only round)
  double detection_seconds = 0;
  double response_seconds = 0;
  ZoneWork work;  // of the QPs solved after it
};

struct CollisionResult {
  std::vector<CollisionRound> rounds;
  Positions z;
  std::vector<Impact> impacts;
  Eigen::VectorXd lambda;    // multiplier per impact (0 outside the QP)
  std::vector<char> frozen;  // per cloth vertex: kept at its start position
  std::vector<char> in_qp;   // per impact: its zone was solved by the QP
  // per impact: active (lambda > 0) in a zone whose solution is strict: the impacts to hint
  // in the next step (CollisionOptions::active_hint)
  std::vector<char> settled;
  CollisionStatus status;
};

CollisionResult resolve_collisions(const SurfaceMesh& cloth, const Eigen::VectorXd& vertex_mass,
                                   const SurfaceMesh& obstacle, const CollisionOptions& options);

// The QP constraint of an impact (obstacle vertices have index >= n).
ZoneConstraint zone_constraint(const Impact& impact, long n, const Positions& obstacle_end,
                               double thickness);

}  // namespace diffcloth::collision
