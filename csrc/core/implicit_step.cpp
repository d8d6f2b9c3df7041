// The implicit step's driver: the pattern of A, the assembly of (A, b) and the backward, each
// a loop over the energies of core/energies/ (energy.h), and the projection after the solve.
#include "core/implicit_step.h"

#include <algorithm>
#include <chrono>
#include <stdexcept>

#include "core/energies/energy.h"
#include "core/energies/projection.h"
#include "core/step_diagnosis.h"

namespace diffcloth {

namespace {

// A (block storage), b and the vertex masses.
struct System {
  std::vector<double> blocks;  // 9 per block
  std::vector<double> rhs;     // 3n
  std::vector<double> mass;    // n
};

void vertex_masses(const ClothTopology& t, const StepParameters& p, std::vector<double>* m) {
  m->assign(t.num_vertices, 0.0);
  for (int64_t f = 0; f < t.num_faces; ++f) {
    const double mf = p.density[t.face_material[f]] * t.face_area[f] / 3.0;
    for (int a = 0; a < 3; ++a) (*m)[t.faces[3 * f + a]] += mf;
  }
}

// The positions the geometry-dependent data is read at (wind normals, bending-table angle).
inline const double* geometry_of(const StepParameters& p, const double* x) {
  return p.geometry_x ? p.geometry_x : x;
}

void assemble(const ClothTopology& t, const SystemPattern& sp, const StepParameters& p,
              const double* x, const double* v, System* sys, const ParallelFor& pfor) {
  vertex_masses(t, p, &sys->mass);
  sys->blocks.assign(9 * sp.pattern->num_blocks(), 0.0);
  sys->rhs.assign(3 * t.num_vertices, 0.0);
  const AssemblyContext ctx{
      t,   sp, p, x, v, geometry_of(p, x), sys->mass.data(), sys->blocks.data(), sys->rhs.data(),
      pfor};
  int count = 0;
  const Energy* const* energies = step_energies(&count);
  for (int e = 0; e < count; ++e) energies[e]->assemble(ctx);
}

std::shared_ptr<const SystemPattern> system_for(const ClothTopology& t, const StepParameters& p) {
  std::vector<std::pair<int64_t, int64_t>> extra;
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const int64_t* vi = p.proximity_verts + 4 * c;
    for (int a = 0; a < 4; ++a)
      for (int b = a + 1; b < 4; ++b)
        if (vi[a] < p.num_vertices && vi[b] < p.num_vertices)  // cloth vertices only
          extra.emplace_back(std::min(vi[a], vi[b]), std::max(vi[a], vi[b]));
  }
  return t.system_with(extra);
}

// The numeric factor of the assembled A; if A is not positive definite, an error that says why
// (core/step_diagnosis.h).
std::shared_ptr<CholeskyFactor> factor_system(const ClothTopology& t, const StepParameters& p,
                                              const SystemPattern& sp, const System& sys,
                                              const double* x, const double* v) {
  std::vector<double> values(sp.pattern->entry_source().size());
  sp.pattern->to_csc(sys.blocks.data(), values.data());
  try {
    return sp.solver->factorize(values.data(), p.num_threads);
  } catch (const NotPositiveDefinite& e) {
    throw std::runtime_error(
        diagnose_indefinite_step(t, p, x, v, sys.mass.data(), e.column >= 0 ? e.column / 3 : -1));
  }
}

void build_system_pattern(const ClothTopology& t,
                          const std::vector<std::pair<int64_t, int64_t>>& extra, bool quick,
                          SystemPattern* sp) {
  std::vector<std::pair<int64_t, int64_t>> pairs;
  pairs.reserve(3 * t.num_faces + 6 * t.num_hinges + extra.size());
  for (int64_t f = 0; f < t.num_faces; ++f)
    for (int a = 0; a < 3; ++a)
      for (int c = a + 1; c < 3; ++c) pairs.emplace_back(t.faces[3 * f + a], t.faces[3 * f + c]);
  for (int64_t h = 0; h < t.num_hinges; ++h)
    for (int a = 0; a < 4; ++a)
      for (int c = a + 1; c < 4; ++c) pairs.emplace_back(t.hinges[4 * h + a], t.hinges[4 * h + c]);
  pairs.insert(pairs.end(), extra.begin(), extra.end());
  sp->pattern = std::make_unique<BlockPattern>(t.num_vertices, pairs);
  const BlockPattern& pat = *sp->pattern;
  auto local_blocks = [&](int nv, const int64_t* vi, int64_t* out) {
    for (int a = 0; a < nv; ++a)
      for (int c = 0; c < nv; ++c) out[a * nv + c] = vi[a] <= vi[c] ? pat.block(vi[a], vi[c]) : -1;
  };
  sp->face_block.resize(9 * t.num_faces);
  for (int64_t f = 0; f < t.num_faces; ++f)
    local_blocks(3, &t.faces[3 * f], &sp->face_block[9 * f]);
  sp->hinge_block.resize(16 * t.num_hinges);
  for (int64_t h = 0; h < t.num_hinges; ++h)
    local_blocks(4, &t.hinges[4 * h], &sp->hinge_block[16 * h]);
  sp->diag_block.resize(t.num_vertices);
  for (int64_t i = 0; i < t.num_vertices; ++i) sp->diag_block[i] = pat.block(i, i);
  sp->solver = std::make_shared<CholmodSolver>(static_cast<int>(3 * t.num_vertices), pat.col_ptr(),
                                               pat.row_index(), quick);
}

}  // namespace

// ---------------------------------------------------------------------------------------------
void ClothTopology::finalize() { build_system_pattern(*this, {}, false, &system); }

std::shared_ptr<const SystemPattern> ClothTopology::system_with(
    const std::vector<std::pair<int64_t, int64_t>>& extra_pairs) const {
  std::vector<std::pair<int64_t, int64_t>> missing;
  for (const auto& pr : extra_pairs)
    if (system.pattern->block(pr.first, pr.second) < 0) missing.push_back(pr);
  // A view of the mesh's own pattern (not owned: the topology outlives its steps).
  if (missing.empty())
    return std::shared_ptr<const SystemPattern>(&system, [](const SystemPattern*) {});
  std::sort(missing.begin(), missing.end());
  missing.erase(std::unique(missing.begin(), missing.end()), missing.end());
  std::lock_guard<std::mutex> lock(cache_mutex_);
  if (cached_system_ && cached_extra_ == missing) return cached_system_;
  auto sp = std::make_shared<SystemPattern>();
  build_system_pattern(*this, missing, true, sp.get());
  cached_extra_ = missing;
  cached_system_ = sp;
  return sp;
}

void implicit_step_forward(const ClothTopology& t, const StepParameters& p, const double* x,
                           const double* v, double* x_new, double* v_new,
                           std::shared_ptr<CholeskyFactor>* factor_out, const ParallelFor& pfor) {
  const auto sp = system_for(t, p);
  System sys;
  assemble(t, *sp, p, x, v, &sys, pfor);
  std::shared_ptr<CholeskyFactor> L = factor_system(t, p, *sp, sys, x, v);
  const int64_t nd = 3 * t.num_vertices;
  std::vector<double> dv(nd), delta(nd, 0.0);
  L->solve(sys.rhs.data(), dv.data());
  projection(p, t.num_vertices, x, sys.mass.data(), delta.data());
  for (int64_t k = 0; k < nd; ++k) {
    v_new[k] = v[k] + dv[k];
    x_new[k] = x[k] + delta[k] + p.dt * v_new[k];
  }
  if (factor_out) *factor_out = std::move(L);
}

void implicit_step_backward(const ClothTopology& t, const StepParameters& p, const double* x,
                            const double* v, const double* v_new, const double* gx_new,
                            const double* gv_new, const CholeskyFactor* factor,
                            const StepGradients& g, const ParallelFor& pfor) {
  const int64_t n = t.num_vertices, nd = 3 * n;
  const double dt = p.dt;
  std::vector<double> gdv(nd), y(nd), dv(nd), w(nd);
  for (int64_t k = 0; k < nd; ++k) {
    gdv[k] = gv_new[k] + dt * gx_new[k];
    dv[k] = v_new[k] - v[k];
    w[k] = v[k] + dv[k];
  }
  std::shared_ptr<CholeskyFactor> refactored;
  if (!factor) {
    const auto sp = system_for(t, p);
    System sys;
    assemble(t, *sp, p, x, v, &sys, pfor);
    refactored = factor_system(t, p, *sp, sys, x, v);
    factor = refactored.get();
  }
  factor->solve(gdv.data(), y.data());

  // Direct dependence: x' = x + P(x) + dt (v + dv), v' = v + dv.
  if (g.x)
    for (int64_t k = 0; k < nd; ++k) g.x[k] += gx_new[k];
  if (g.v)
    for (int64_t k = 0; k < nd; ++k) g.v[k] += gdv[k];
  std::vector<double> mass;
  vertex_masses(t, p, &mass);
  std::vector<double> g_mass(n, 0.0);  // dL/d(vertex mass)

  const bool lagged = p.geometry_x != nullptr;
  const AdjointContext ctx{t,
                           p,
                           x,
                           v,
                           geometry_of(p, x),
                           lagged,
                           mass.data(),
                           y.data(),
                           dv.data(),
                           v_new,
                           w.data(),
                           g,
                           lagged ? g.geometry_x : g.x,
                           g_mass.data(),
                           pfor};
  int count = 0;
  const Energy* const* energies = step_energies(&count);
  for (int e = 0; e < count; ++e) energies[e]->adjoint(ctx);
  projection_adjoint(ctx, gx_new);

  if (g.density)
    for (int64_t f = 0; f < t.num_faces; ++f) {
      double s = 0.0;
      for (int a = 0; a < 3; ++a) s += g_mass[t.faces[3 * f + a]];
      g.density[t.face_material[f]] += s * t.face_area[f] / 3.0;
    }
}

void implicit_step_profile(const ClothTopology& t, const StepParameters& p, const double* x,
                           const double* v, int repeats, double seconds[3],
                           const ParallelFor& pfor) {
  using clock = std::chrono::steady_clock;
  seconds[0] = seconds[1] = seconds[2] = 0.0;
  std::vector<double> dv(3 * t.num_vertices);
  const auto sp = system_for(t, p);
  for (int r = 0; r < repeats; ++r) {
    System sys;
    const auto t0 = clock::now();
    assemble(t, *sp, p, x, v, &sys, pfor);
    const auto t1 = clock::now();
    std::shared_ptr<CholeskyFactor> L = factor_system(t, p, *sp, sys, x, v);
    const auto t2 = clock::now();
    L->solve(sys.rhs.data(), dv.data());
    const auto t3 = clock::now();
    seconds[0] += std::chrono::duration<double>(t1 - t0).count();
    seconds[1] += std::chrono::duration<double>(t2 - t1).count();
    seconds[2] += std::chrono::duration<double>(t3 - t2).count();
  }
  for (int k = 0; k < 3; ++k) seconds[k] /= repeats;
}

}  // namespace diffcloth
