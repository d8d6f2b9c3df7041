// The common interface of the step's energies (forces). Each term of the implicit step is one
// module in this folder that provides
//   assemble: its contribution to the system, A += c_e (-J_e) and b += dt f_e + c_e J_e v;
//   adjoint:  its contribution to the backward, the derivative of y^T phi, phi = b - A dv
//             (dv held fixed), with respect to x, v, the geometry positions, the vertex masses
//             and its own parameters, including the derivative of its Jacobian.
// The step (core/implicit_step_system.cpp, core/implicit_step_backward.cpp) loops over
// `step_energies()`. Adding an energy is one file that defines `const Energy NAME_energy` (its
// name, elements, assemble and adjoint) and one entry in DC_STEP_ENERGIES below.
#pragma once

#include <algorithm>
#include <cstdint>
#include <vector>

#include "core/implicit_step.h"
#include "core/vec3.h"

// The energies in the order they are assembled and differentiated.
#define DC_STEP_ENERGIES(X) \
  X(stretching)             \
  X(wind)                   \
  X(bending)                \
  X(inertia)                \
  X(explicit_forces)        \
  X(handles)                \
  X(proximity_repulsion)    \
  X(proximity_friction)

namespace diffcloth {

// What an energy's assembly reads and where it writes.
struct AssemblyContext {
  const ClothTopology& topo;
  const SystemPattern& system;  // the pattern of A (with the proximity pairs)
  const StepParameters& p;
  const double* x;         // n x 3
  const double* v;         // n x 3
  const double* geometry;  // n x 3: p.geometry_x, or x itself
  const double* mass;      // n: vertex masses
  double* blocks;          // A: 9 doubles per block of system.pattern (upper triangle)
  double* rhs;             // b: 3n
  const ParallelFor& pfor;
};

// What an energy's adjoint reads and where it adds: dL/d(input) += d(y^T phi)/d(input).
struct AdjointContext {
  const ClothTopology& topo;
  const StepParameters& p;
  const double* x;
  const double* v;
  const double* geometry;
  bool lagged;             // geometry positions apart from x (p.geometry_x set)
  const double* mass;      // n
  const double* y;         // 3n: A^-1 dL/d(dv)
  const double* dv;        // 3n: v' - v
  const double* v_new;     // 3n: v' as the forward returned it
  const double* w;         // 3n: v + dv, the velocity J is applied to in phi
  const StepGradients& g;  // null entries are not wanted
  double* g_geometry;      // gradient wrt the geometry positions: g.geometry_x, or g.x
  double* g_mass;          // n: dL/d(vertex mass), turned into dL/d(density) by the step
  const ParallelFor& pfor;
};

struct Energy {
  const char* name;
  // The elements the energy assembles in this step (faces, hinges, vertices, handles or
  // pairs); 0: the scene does not need it, and its assembly does not run (its adjoint still
  // runs: a gradient can be wanted at a zero value).
  int64_t (*elements)(const ClothTopology&, const StepParameters&);
  void (*assemble)(const AssemblyContext&);
  void (*adjoint)(const AdjointContext&);
};

#define DC_DECLARE_ENERGY(name) extern const Energy name##_energy;
DC_STEP_ENERGIES(DC_DECLARE_ENERGY)
#undef DC_DECLARE_ENERGY

// The energies of DC_STEP_ENERGIES, in order; `count` receives their number.
const Energy* const* step_energies(int* count);

// ---- helpers shared by the modules ----------------------------------------------------------
using V = V3<double>;

// How far ahead of x the position-dependent forces are linearized, in time: the coefficient
// c_e = dt (lead + d_e) of the elastic terms and dt lead of the handles and the repulsion.
// lead = dt in the linearized step (forces at x + dt v'); lead = 0 when the energies assemble
// the residual of the implicit Euler equations at given end positions (the Newton iterations,
// core/implicit_step_system.cpp): then b - A dv = dt f(x_end) + dt d J (v + dv) - M dv.
inline double position_lead(const StepParameters& p) { return p.residual_mode ? 0.0 : p.dt; }

inline V load3(const double* p, int64_t i) { return V(p[3 * i], p[3 * i + 1], p[3 * i + 2]); }
inline void add3(double* p, int64_t i, const V& a) {
  p[3 * i] += a.x, p[3 * i + 1] += a.y, p[3 * i + 2] += a.z;
}
// r = dt f - K v = dt f + c J v for one element of NV vertices: the element's part of b, with
// K = -c J its local matrix (3 NV square, row-major).
template <int NV>
inline void element_rhs(const double* K, const double* force, const int64_t* vi, const double* v,
                        double dt, double* r) {
  for (int a = 0; a < 3 * NV; ++a) {
    double Kv = 0.0;
    for (int bb = 0; bb < 3 * NV; ++bb) Kv += K[3 * NV * a + bb] * v[3 * vi[bb / 3] + bb % 3];
    r[a] = dt * force[a] - Kv;
  }
}

// Adds the per-element local matrices K (3 NV square, row-major, `count` elements) to the
// blocks of A through the elements' block maps `blk` (NV*NV per element, -1: skipped) and the
// local vectors r (3 NV) to b. Serial, in element order.
template <int NV>
inline void scatter_elements(int64_t count, const int64_t* verts, const int64_t* blk,
                             const double* K, const double* r, double* blocks, double* rhs) {
  constexpr int nd = 3 * NV;
  for (int64_t e = 0; e < count; ++e) {
    const int64_t* vi = verts + NV * e;
    const int64_t* be = blk + NV * NV * e;
    const double* Ke = K + nd * nd * e;
    const double* re = r + nd * e;
    for (int a = 0; a < NV; ++a) {
      for (int q = 0; q < 3; ++q) rhs[3 * vi[a] + q] += re[3 * a + q];
      for (int c = 0; c < NV; ++c) {
        const int64_t bi = be[a * NV + c];
        if (bi < 0) continue;
        double* dst = blocks + 9 * bi;
        for (int rr = 0; rr < 3; ++rr)
          for (int q = 0; q < 3; ++q) dst[3 * rr + q] += Ke[(3 * a + rr) * nd + 3 * c + q];
      }
    }
  }
}

// Elements per chunk of the parallel loops over elements.
constexpr int64_t kElementGrain = 64;

// The element loops below run in blocks of elements whose local results take about this many
// bytes: a block is evaluated in parallel and added serially while its results are still in
// cache, and the storage is one block's, not every element's. Kept for all elements, the
// hinges' local matrices alone were 56 MB at 128x128, paged in afresh at every step: the wind
// scene's assembly took 51-53 ms there, now 18-19 ms (Simulator.profile_step, 1 thread, both
// builds by turns, 3 rounds; unchanged at 64x64).
constexpr int64_t kElementBlockBytes = int64_t{512} << 10;

inline int64_t elements_per_block(int64_t bytes_per_element) {
  const int64_t chunks =
      std::max<int64_t>(1, kElementBlockBytes / (bytes_per_element * kElementGrain));
  return chunks * kElementGrain;
}

// Runs body(first, n) over the consecutive blocks [first, first + n) of at most `block`
// elements that cover [0, count), in order.
template <class Body>
void for_each_block(int64_t count, int64_t block, const Body& body) {
  for (int64_t first = 0; first < count; first += block)
    body(first, std::min(block, count - first));
}

// Evaluates compute(e, out) for every element e in parallel, each into its own zeroed Out, then
// add(e, out) serially in element order (so that the sums do not depend on the threads), block
// by block.
template <class Out, class Compute, class Add>
void map_elements(const ParallelFor& pfor, int64_t count, const Compute& compute, const Add& add) {
  if (count <= 0) return;
  const int64_t block = std::min(count, elements_per_block(sizeof(Out)));
  std::vector<Out> outs(block);
  for_each_block(count, block, [&](int64_t first, int64_t n) {
    if (first > 0) std::fill(outs.begin(), outs.begin() + n, Out{});
    pfor(n, kElementGrain, [&](int64_t begin, int64_t end) {
      for (int64_t e = begin; e < end; ++e) compute(first + e, outs[e]);
    });
    for (int64_t e = 0; e < n; ++e) add(first + e, outs[e]);
  });
}

// The assembly of an energy of NV-vertex elements: compute(e, K, r) writes element e's local
// matrix K (3 NV square, row-major, every entry) and local vector r (3 NV) in parallel, and
// scatter_elements adds them to A and b serially in element order, block by block.
template <int NV, class Compute>
void assemble_elements(const ParallelFor& pfor, int64_t count, const int64_t* verts,
                       const int64_t* blk, double* blocks, double* rhs, const Compute& compute) {
  if (count <= 0) return;
  constexpr int64_t nd = 3 * NV;
  const int64_t block = std::min(count, elements_per_block(8 * (nd * nd + nd)));
  std::vector<double> K(nd * nd * block), r(nd * block);
  for_each_block(count, block, [&](int64_t first, int64_t n) {
    pfor(n, kElementGrain, [&](int64_t begin, int64_t end) {
      for (int64_t e = begin; e < end; ++e) compute(first + e, &K[nd * nd * e], &r[nd * e]);
    });
    scatter_elements<NV>(n, verts + NV * first, blk + NV * NV * first, K.data(), r.data(), blocks,
                         rhs);
  });
}

// g[vi[a]] += local[a] over an element's NV vertices (3 coordinates each); nothing if g is null.
template <int NV>
inline void add_to_vertices(double* g, const int64_t* vi, const double* local) {
  if (!g) return;
  for (int a = 0; a < NV; ++a)
    for (int q = 0; q < 3; ++q) g[3 * vi[a] + q] += local[3 * a + q];
}

// Adds the symmetric 3x3 matrix s * M to the block of vertices (i, j) (a proximity pair).
void add_block(const SystemPattern& sp, double* blocks, int64_t i, int64_t j, const double M[9],
               double s);

}  // namespace diffcloth
