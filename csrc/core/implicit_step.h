// One linearized implicit Euler step of the cloth (Liang, Lin, Koltun 2019, sec. 3.2; ArcSim) and its exact backward.
//
//   A  = M - dt^2 J_ext - dt (dt + d) J_int,   b = dt f + dt (dt + d) J_int v
//   dv = A^-1 b,   v' = v + dv,   x' = x + dt v'
//
// J_int holds stretching and bending, J_ext the handles; wind, gravity and external forces are
// explicit. The backward solves A y = dL/d(dv) with the forward's factor and differentiates
// phi = b - A dv (dv held fixed) with cotangent y, including the derivative of J itself.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <vector>

#include "core/cholmod_solver.h"
#include "core/sparse_system.h"

namespace diffcloth {

// Runs fn(begin, end) over [0, n) in chunks, possibly in parallel.
using ParallelFor = std::function<void(int64_t n, const std::function<void(int64_t, int64_t)>& fn)>;

// Static description of a (possibly multi-cloth) mesh: topology, rest shape, material indices,
// the pattern of A and its symbolic factorization.
struct ClothTopology {
  int64_t num_vertices = 0;
  int64_t num_faces = 0;
  int64_t num_hinges = 0;
  std::vector<int64_t> faces;          // 3F
  std::vector<int64_t> face_material;  // F
  std::vector<double> face_du, face_dv;  // 3F: x_u = sum_k du_k x_k, x_v = sum_k dv_k x_k
  std::vector<double> face_area;         // F, rest area (m^2)
  std::vector<int64_t> hinges;           // 4H: x0, x1 (edge), x2 (face A), x3 (face B)
  std::vector<int64_t> hinge_material;   // 2H: materials of faces A and B
  std::vector<double> hinge_coeff;       // H: l^2 / (4 (aA + aB))
  std::vector<double> hinge_kappa;       // H: l / (aA + aB) / 10, curvature index per radian
  std::vector<double> hinge_bias;        // H: edge direction in material space, [0, 2] x 45 deg
  std::vector<double> hinge_theta0;      // H: rest angle
  std::unique_ptr<BlockPattern> pattern;
  std::vector<int64_t> face_block;   // 9F: block of local pair (k, l), -1 where row > col
  std::vector<int64_t> hinge_block;  // 16H
  std::vector<int64_t> diag_block;   // n
  std::shared_ptr<CholmodSolver> solver;

  // Builds the pattern, block maps and the CHOLMOD analysis from the fields above.
  void finalize();
};

struct StepParameters {
  int64_t num_materials = 0;
  const double* density = nullptr;     // M, kg/m^2 (thicken and multipliers applied)
  const double* stretching = nullptr;  // M x 6 x 4, N/m
  const double* bending = nullptr;     // M x 3 x 5, N m
  const double* damping = nullptr;     // M, s
  double gravity[3] = {0, 0, 0};
  double wind_velocity[3] = {0, 0, 0};
  double wind_density = 0.0;
  double wind_drag = 0.0;
  const double* external_force = nullptr;  // n x 3 or null
  int64_t num_handles = 0;
  const int64_t* handle_nodes = nullptr;   // H
  const double* handle_targets = nullptr;  // H x 3
  double handle_stiffness = 0.0;
  double dt = 0.0;
  int num_threads = 1;
};

// Forward. Writes x' and v' (n x 3). If `factor` is non-null the numeric factor of A is
// returned through it for reuse by the backward.
void implicit_step_forward(const ClothTopology& topo, const StepParameters& p, const double* x,
                           const double* v, double* x_new, double* v_new,
                           std::shared_ptr<CholeskyFactor>* factor, const ParallelFor& pfor);

// Gradients; a null pointer means "not wanted" and skips that work.
struct StepGradients {
  double* x = nullptr;               // n x 3
  double* v = nullptr;               // n x 3
  double* density = nullptr;         // M
  double* stretching = nullptr;      // M x 24
  double* bending = nullptr;         // M x 15
  double* damping = nullptr;         // M
  double* gravity = nullptr;         // 3
  double* wind_velocity = nullptr;   // 3
  double* wind_density = nullptr;    // 1
  double* wind_drag = nullptr;       // 1
  double* external_force = nullptr;  // n x 3
  double* handle_targets = nullptr;  // H x 3
  double* handle_stiffness = nullptr;  // 1
};

// Backward from dL/dx' and dL/dv'. `v_new` is the forward's output (dv = v_new - v). `factor`
// may be null, in which case A is assembled and factored again.
void implicit_step_backward(const ClothTopology& topo, const StepParameters& p, const double* x,
                            const double* v, const double* v_new, const double* grad_x_new,
                            const double* grad_v_new, const CholeskyFactor* factor,
                            const StepGradients& g, const ParallelFor& pfor);

}  // namespace diffcloth

namespace diffcloth {
// Times the parts of a forward step, averaged over `repeats`: seconds[0] assembly of A and b,
// seconds[1] numeric factorization, seconds[2] one solve with the factor.
void implicit_step_profile(const ClothTopology& topo, const StepParameters& p, const double* x,
                           const double* v, int repeats, double seconds[3],
                           const ParallelFor& pfor);
}  // namespace diffcloth
