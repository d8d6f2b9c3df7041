// The implicit step's linear system: the pattern of A (the mesh's own and with the proximity
// pairs), the assembly of (A, b) as a loop over the energies of core/energies/ (energy.h), its
// factor, and the residual system of the implicit Euler equations.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <stdexcept>

#include "core/energies/energy.h"
#include "core/implicit_step_internal.h"
#include "core/step_diagnosis.h"

namespace diffcloth {

namespace detail {

void vertex_masses(const ClothTopology& t, const StepParameters& p, std::vector<double>* m) {
  m->assign(t.num_vertices, 0.0);
  for (int64_t f = 0; f < t.num_faces; ++f) {
    const double mf = p.density[t.face_material[f]] * t.face_area[f] / 3.0;
    for (int a = 0; a < 3; ++a) (*m)[t.faces[3 * f + a]] += mf;
  }
}

void assemble(const ClothTopology& t, const SystemPattern& sp, const StepParameters& p,
              const double* x, const double* v, System* sys, const ParallelFor& pfor,
              NewtonReport* report) {
  vertex_masses(t, p, &sys->mass);
  sys->blocks.assign(9 * sp.pattern->num_blocks(), 0.0);
  sys->rhs.assign(3 * t.num_vertices, 0.0);
  const AssemblyContext ctx{
      t,   sp, p, x, v, geometry_of(p, x), sys->mass.data(), sys->blocks.data(), sys->rhs.data(),
      pfor};
  int count = 0;
  const Energy* const* energies = step_energies(&count);
  if (report && report->energy_seconds.empty())
    report->energy_seconds.assign(count, 0.0), report->energy_elements.assign(count, 0);
  for (int e = 0; e < count; ++e) {
    const int64_t elements = energies[e]->elements(t, p);
    if (elements == 0) continue;
    const auto t0 = Clock::now();
    energies[e]->assemble(ctx);
    if (report)
      report->energy_seconds[e] += seconds_since(t0), report->energy_elements[e] += elements;
  }
}

std::shared_ptr<const SystemPattern> system_for(const ClothTopology& t, const StepParameters& p,
                                                bool* built) {
  std::vector<std::pair<int64_t, int64_t>> extra;
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const int64_t* vi = p.proximity_verts + 4 * c;
    for (int a = 0; a < 4; ++a)
      for (int b = a + 1; b < 4; ++b)
        if (vi[a] < p.num_vertices && vi[b] < p.num_vertices)  // cloth vertices only
          extra.emplace_back(std::min(vi[a], vi[b]), std::max(vi[a], vi[b]));
  }
  return t.system_with(extra, built);
}

std::shared_ptr<CholeskyFactor> factor_blocks(const ClothTopology& t, const StepParameters& p,
                                              const SystemPattern& sp, const double* blocks,
                                              const double* mass, const double* x, const double* v,
                                              NewtonReport* report) {
  const auto t0 = Clock::now();
  struct Timer {
    NewtonReport* r;
    Clock::time_point t0;
    ~Timer() {
      if (r) r->factor_seconds += seconds_since(t0), ++r->solver.factorizations;
    }
  } timer{report, t0};
  std::vector<double> values(sp.pattern->entry_source().size());
  sp.pattern->to_csc(blocks, values.data());
  try {
    return sp.solver->factorize(values.data());
  } catch (const NotPositiveDefinite& e) {
    throw std::runtime_error(
        diagnose_indefinite_step(t, p, x, v, mass, e.column >= 0 ? e.column / 3 : -1));
  }
}

std::shared_ptr<CholeskyFactor> factor_system(const ClothTopology& t, const StepParameters& p,
                                              const SystemPattern& sp, const System& sys,
                                              const double* x, const double* v,
                                              NewtonReport* report) {
  return factor_blocks(t, p, sp, sys.blocks.data(), sys.mass.data(), x, v, report);
}

double norm_of(const std::vector<double>& a) {
  double s = 0.0;
  for (double x : a) s += x * x;
  return std::sqrt(s);
}

void residual_at(const ClothTopology& t, const SystemPattern& sp, const StepParameters& p,
                 const double* x, const double* v, const double* w, Residual* out,
                 const ParallelFor& pfor, NewtonReport* report) {
  const int64_t nd = 3 * t.num_vertices;
  StepParameters q = p;
  q.residual_mode = true;
  out->xe.resize(nd);
  std::vector<double> dw(nd), Adw(nd), mdw(nd), mg(nd);
  for (int64_t k = 0; k < nd; ++k) out->xe[k] = x[k] + p.dt * w[k], dw[k] = w[k] - v[k];
  assemble(t, sp, q, out->xe.data(), v, &out->sys, pfor, report);
  sp.pattern->multiply(out->sys.blocks.data(), dw.data(), Adw.data());
  out->r.resize(nd);
  for (int64_t k = 0; k < nd; ++k) {
    out->r[k] = out->sys.rhs[k] - Adw[k];
    mdw[k] = out->sys.mass[k / 3] * dw[k];
    mg[k] = p.dt * out->sys.mass[k / 3] * p.gravity[k % 3];
  }
  const double scale = std::max(norm_of(mdw), norm_of(mg));
  out->relative = norm_of(out->r) / (scale > 0.0 ? scale : 1.0);
}

}  // namespace detail

namespace {

// The extended patterns a topology keeps (ClothTopology::system_with): at most this many, of
// at most this many bytes in all (the block maps and the compressed columns; the newest is
// kept whatever its size).
constexpr size_t kExtendedPatterns = 32;
constexpr int64_t kExtendedPatternBytes = int64_t{64} << 20;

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
  static std::atomic<uint64_t> next_id{1};
  sp->id = next_id++;
}

}  // namespace

std::vector<std::string> step_energy_names() {
  int count = 0;
  const Energy* const* energies = step_energies(&count);
  std::vector<std::string> names;
  for (int e = 0; e < count; ++e) names.emplace_back(energies[e]->name);
  return names;
}

void ClothTopology::finalize() { build_system_pattern(*this, {}, false, &system); }

std::shared_ptr<const SystemPattern> ClothTopology::system_with(
    const std::vector<std::pair<int64_t, int64_t>>& extra_pairs, bool* built) const {
  if (built) *built = false;
  std::vector<std::pair<int64_t, int64_t>> missing;
  for (const auto& pr : extra_pairs)
    if (system.pattern->block(pr.first, pr.second) < 0) missing.push_back(pr);
  // A view of the mesh's own pattern (not owned: the topology outlives its steps).
  if (missing.empty())
    return std::shared_ptr<const SystemPattern>(&system, [](const SystemPattern*) {});
  std::sort(missing.begin(), missing.end());
  missing.erase(std::unique(missing.begin(), missing.end()), missing.end());
  std::lock_guard<std::mutex> lock(cache_mutex_);
  for (size_t k = 0; k < extended_.size(); ++k)
    if (extended_[k].missing == missing) {
      std::rotate(extended_.begin(), extended_.begin() + k, extended_.begin() + k + 1);
      return extended_.front().system;
    }
  auto sp = std::make_shared<SystemPattern>();
  build_system_pattern(*this, missing, true, sp.get());
  if (built) *built = true;
  // Kept: the last kExtendedPatterns patterns within kExtendedPatternBytes. A batch's scenes
  // step in turn, each with its own proximity pairs: a single pattern kept made each scene's
  // step build (and analyse) the one the scene before had replaced, measured on the 8 throws
  // of a vector environment with random actions at 36% of the steps, 0.32 ms each.
  const BlockPattern& pat = *sp->pattern;
  const int64_t bytes = 8 * (3 * pat.num_blocks() +
                             static_cast<int64_t>(sp->face_block.size() + sp->hinge_block.size() +
                                                  sp->diag_block.size())) +
                        24 * static_cast<int64_t>(pat.entry_source().size());
  extended_.insert(extended_.begin(), Extended{std::move(missing), sp, bytes});
  int64_t total = 0;
  size_t keep = 0;
  while (keep < extended_.size() && keep < kExtendedPatterns &&
         (keep == 0 || total + extended_[keep].bytes <= kExtendedPatternBytes))
    total += extended_[keep++].bytes;
  extended_.resize(keep);
  return sp;
}

}  // namespace diffcloth
