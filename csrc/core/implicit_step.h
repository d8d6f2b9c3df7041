// One linearized implicit Euler step of the cloth (Liang, Lin, Koltun 2019, sec. 3.2; ArcSim) and
// its exact backward.
//
//   A  = M - sum_e c_e J_e,   b = dt f + sum_e c_e J_e v
//   dv = A^-1 b,   v' = v + dv,   x' = x + P(x) + dt v'
//
// J_e is each force's Jacobian (stretching and bending with c_e = dt (dt + d), handles and
// proximity repulsion with c_e = dt^2); wind, gravity and external forces are explicit;
// proximity friction adds dt f_fric to b and its velocity Jacobian to A (ArcSim,
// add_friction_forces). P moves pairs closer than the projection thickness apart (ArcSim,
// project_outside). The backward solves A y = dL/d(dv) with the forward's factor and
// differentiates phi = b - A dv (dv held fixed) with cotangent y, including the derivative of
// J itself.
//
// Each force is a module of core/energies/ (energies/energy.h: assemble and adjoint per
// energy); the projection is core/energies/projection.h; the inputs are declared once in
// core/step_inputs.h.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "core/cholmod_solver.h"
#include "core/factor_reuse.h"
#include "core/parallel.h"
#include "core/sparse_system.h"
#include "core/step_inputs.h"

namespace diffcloth {

// The pattern of A, the block of every element's vertex pair and the CHOLMOD analysis.
struct SystemPattern {
  std::shared_ptr<const BlockPattern> pattern;
  std::vector<int64_t> face_block;   // 9F: block of local pair (k, l), -1 where row > col
  std::vector<int64_t> hinge_block;  // 16H
  std::vector<int64_t> diag_block;   // n
  std::shared_ptr<CholmodSolver> solver;
  // Unique per pattern built (a replica's is its source's): what a recent factor is checked by.
  uint64_t id = 0;
};

// Static description of a (possibly multi-cloth) mesh: topology, rest shape, material indices,
// the pattern of A and its symbolic factorization.
struct ClothTopology {
  int64_t num_vertices = 0;
  int64_t num_faces = 0;
  int64_t num_hinges = 0;
  std::vector<int64_t> faces;            // 3F
  std::vector<int64_t> face_material;    // F
  std::vector<double> face_du, face_dv;  // 3F: x_u = sum_k du_k x_k, x_v = sum_k dv_k x_k
  std::vector<double> face_area;         // F, rest area (m^2)
  std::vector<int64_t> hinges;           // 4H: x0, x1 (edge), x2 (face A), x3 (face B)
  std::vector<int64_t> hinge_material;   // 2H: materials of faces A and B
  std::vector<double> hinge_coeff;       // H: l^2 / (4 (aA + aB))
  std::vector<double> hinge_kappa;       // H: l / (aA + aB) / 10, curvature index per radian
  std::vector<double> hinge_bias;        // H: edge direction in material space, [0, 2] x 45 deg
  std::vector<double> hinge_theta0;      // H: rest angle
  SystemPattern system;                  // the mesh's own pattern
  // The scenes' recent factors (core/factor_reuse.h), shared with the replicas.
  std::shared_ptr<RecentFactors> recent_factors = std::make_shared<RecentFactors>();

  // Builds the pattern, block maps and the CHOLMOD analysis from the fields above.
  void finalize();

  // The pattern of A with these extra vertex pairs (proximity constraints): the mesh's own
  // when none is missing from it, else an extended one (analysed by AMD, kept for the later
  // steps with the same missing pairs: the last few such patterns, see system_with).
  // `built`, if given, is set when the pattern was built for this call.
  std::shared_ptr<const SystemPattern> system_with(
      const std::vector<std::pair<int64_t, int64_t>>& extra, bool* built = nullptr) const;

 private:
  using PairList = std::vector<std::pair<int64_t, int64_t>>;
  mutable std::mutex cache_mutex_;
  // The extended patterns built last, the most recently used first, each with its missing
  // pairs and approximate bytes.
  struct Extended {
    PairList missing;
    std::shared_ptr<const SystemPattern> system;
    int64_t bytes = 0;
  };
  mutable std::vector<Extended> extended_;
};

// The step's parameters: one field per input of the tables in core/step_inputs.h (arrays as
// pointers, null when empty; 0-dim tensors and scalars by value), and the sizes and options
// derived from them.
struct StepParameters {
  DC_STEP_TENSORS(DC_PARAMETER_FIELD)
  DC_STEP_SCALARS(DC_SCALAR_FIELD)
  int64_t num_materials = 0;          // M
  int64_t num_handles = 0;            // K
  int64_t num_proximity = 0;          // P (see core/proximity.h)
  int64_t num_vertices = 0;           // n: proximity indices from n on are obstacle vertices
  int64_t num_obstacle_vertices = 0;  // O

  // Model options (ModelOptions in Python), one per bit of model_flags (core/step_inputs.h).
#define DC_FLAG_FIELD(name, bit, doc) bool name = false;
  DC_MODEL_FLAGS(DC_FLAG_FIELD)
#undef DC_FLAG_FIELD
  // The energies assemble the residual of the implicit Euler equations (energy.h,
  // position_lead); set by the Newton iterations of the step, never an input.
  bool residual_mode = false;
};

// How a step went: the iterations taken (1: the linearized step alone) and the residual
// reached, |R(v')| / max(|M (v' - v)|, dt |M g|) of the implicit Euler equations (-1 when not
// computed: p.newton_iterations == 1); and where its time went: per energy (in the order of
// step_energies) the seconds of its assembly and the elements it assembled, summed over the
// step's assemblies (0 and 0 for an energy the scene does not need, which is not run), the
// factorizations and the solves.
struct NewtonReport {
  int iterations = 1;
  double residual = -1.0;
  std::vector<double> energy_seconds;    // per energy
  std::vector<int64_t> energy_elements;  // per energy
  // the implicit contact (core/contact.h): its pairs, those with friction, and the seconds of
  // its own work (the pairs' terms and the line searches; its factorizations and solves are
  // counted with the others)
  int64_t contact_pairs = 0;
  int64_t contact_friction_pairs = 0;
  double contact_seconds = 0.0;
  double factor_seconds = 0.0;
  double solve_seconds = 0.0;
  SolveCounts solver;  // the linear solves (core/factor_reuse.h)
};

// The names of the step's energies, in order (the entries of NewtonReport's per-energy lists).
std::vector<std::string> step_energy_names();

// Forward. Writes x' and v' (n x 3). If `factor` is non-null the solve of A is returned
// through it for reuse by the backward. With p.linear_solver_reuse (and newton_iterations 1)
// the systems are solved with scene `scene`'s recent factor (core/factor_reuse.h).
//
// With p.newton_iterations == 1 this is the linearized implicit Euler step (ArcSim's):
// (M - sum_e c_e J_e) dv = dt f + sum_e c_e J_e v at x. With more, the step goes on to solve
// the implicit Euler equations R(w) = M (w - v) - dt F(x + dt w, w) = 0 (F: every force at the
// end positions, damping and friction at the end velocity; the wind, the explicit forces and
// the friction's coefficient at the start) by Newton iterations from the linearized step,
// until the relative residual (NewtonReport) is at most newton_tol or newton_iterations in
// all. Each iteration applies P^-1 to the residual, P the linearized step's A at the first end
// positions (one more factorization), accelerated by Anderson's method over the last 20
// iterates; without the stiffness tables' slope and the compressive terms in P the plain
// iteration would converge only linearly.
void implicit_step_forward(const ClothTopology& topo, const StepParameters& p, const double* x,
                           const double* v, double* x_new, double* v_new,
                           std::shared_ptr<StepFactor>* factor, const ParallelFor& pfor,
                           NewtonReport* report = nullptr, int64_t scene = 0);

// Gradients, one per differentiable input, named as the inputs; a null pointer means "not
// wanted" and skips that work. The buffers must be zero on entry: the backward adds into them.
struct StepGradients {
  DC_STEP_TENSORS(DC_GRADIENT_FIELD)
};

// Backward from dL/dx' and dL/dv'. `v_new` is the forward's output (dv = v_new - v). `factor`
// may be null, in which case A is assembled and factored again; `counts` (if given) receives
// what its solves did. With p.newton_iterations > 1
// it is the implicit function theorem's gradient at the forward's end velocity, as the root of
// R: J_R^T y = dL/dw, solved to 1e-13 as the forward solves R = 0, with the linearized step's
// matrix at the converged end positions as preconditioner (factored here: the forward keeps
// no factor for it), exact for the converged root.
void implicit_step_backward(const ClothTopology& topo, const StepParameters& p, const double* x,
                            const double* v, const double* v_new, const double* grad_x_new,
                            const double* grad_v_new, const StepFactor* factor,
                            const StepGradients& g, const ParallelFor& pfor,
                            SolveCounts* counts = nullptr);

// Times the parts of a forward step, averaged over `repeats`: seconds[0] assembly of A and b,
// seconds[1] numeric factorization, seconds[2] one solve with the factor.
void implicit_step_profile(const ClothTopology& topo, const StepParameters& p, const double* x,
                           const double* v, int repeats, double seconds[3],
                           const ParallelFor& pfor);

}  // namespace diffcloth
