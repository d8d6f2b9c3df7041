// Torch kernels of the implicit step. The argument checks and conversions generated from the
// input tables (core/step_inputs.h) and the topology cache (pattern and CHOLMOD analysis, one
// per mesh) are in step_args.cpp, the factors kept for the backward in factor_registry.cpp, the
// batched step in step_batch_ops.cpp.
#include <torch/library.h>
#include <torch/torch.h>

#include <cmath>
#include <string>
#include <vector>

#include "core/implicit_step.h"
#include "ops/factor_registry.h"
#include "ops/step_args.h"
#include "ops/torch_parallel.h"

namespace diffcloth {
namespace {

// The seconds of this thread's last forward step (implicit_step_last_seconds).
thread_local std::vector<double> g_last_seconds;

std::vector<double> implicit_step_last_seconds() { return g_last_seconds; }

std::vector<int64_t> implicit_step_solver_totals(bool backward) {
  const SolveCounts& c = solver_totals(backward);
  return {c.factorizations, c.pcg_solves, c.cg_iterations, c.fallbacks, c.pattern_builds};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> implicit_step(
    DC_STEP_PARAMS bool keep_factor) {
  DC_MAKE_ARGS;
  auto topo = get_topology(topology_key, a);
  const StepParameters p = make_params(a);
  at::Tensor x_new = at::empty_like(a.x), v_new = at::empty_like(a.v);
  std::shared_ptr<StepFactor> L;
  NewtonReport report;
  try {
    implicit_step_forward(*topo, p, a.x.data_ptr<double>(), a.v.data_ptr<double>(),
                          x_new.data_ptr<double>(), v_new.data_ptr<double>(),
                          keep_factor ? &L : nullptr, torch_parallel_for(), &report);
  } catch (const std::exception& e) {
    TORCH_CHECK(false, "implicit_step: ", e.what());
  }
  {
    const double* xn = x_new.data_ptr<double>();
    const double* vn = v_new.data_ptr<double>();
    for (int64_t k = 0; k < x_new.numel(); ++k)
      TORCH_CHECK(std::isfinite(xn[k]) && std::isfinite(vn[k]),
                  "implicit_step produced a non-finite position or velocity (vertex ", k / 3,
                  "); the step is too large for this stiffness or the state is degenerate: "
                  "reduce dt");
  }
  const int64_t id = (keep_factor && L) ? store_factor(std::move(L)) : -1;
  // iterations, residual, the implicit contact's pairs and those with friction, then the
  // elements of each energy; the seconds, which differ from run to run, are not an output:
  // implicit_step_last_seconds reads them.
  const int64_t E = static_cast<int64_t>(report.energy_elements.size());
  at::Tensor info = at::empty({4 + E}, a.x.options());
  double* ip = info.data_ptr<double>();
  ip[0] = static_cast<double>(report.iterations), ip[1] = report.residual;
  ip[2] = static_cast<double>(report.contact_pairs);
  ip[3] = static_cast<double>(report.contact_friction_pairs);
  for (int64_t e = 0; e < E; ++e) ip[4 + e] = static_cast<double>(report.energy_elements[e]);
  solver_totals(false) += report.solver;
  g_last_seconds.assign({report.factor_seconds, report.solve_seconds, report.contact_seconds});
  g_last_seconds.insert(g_last_seconds.end(), report.energy_seconds.begin(),
                        report.energy_seconds.end());
  return {x_new, v_new, at::full({}, id, at::kLong), info};
}

// Gradients of the differentiable inputs, in declaration order (zero where not reached).
std::vector<at::Tensor> implicit_step_backward_impl(const at::Tensor& grad_x_new,
                                                    const at::Tensor& grad_v_new,
                                                    const at::Tensor& v_new,
                                                    DC_STEP_PARAMS const at::Tensor& factor_id,
                                                    const c10::List<bool>& output_mask) {
  DC_MAKE_ARGS;
  Sizes s;
  s.of['n'] = a.x.size(0);
  at::Tensor gxn = grad_x_new.defined() ? grad_x_new : at::zeros_like(a.x);
  at::Tensor gvn = grad_v_new.defined() ? grad_v_new : at::zeros_like(a.x);
  at::Tensor vn = v_new;
  check_tensor(gxn, "grad_x_new", at::kDouble, "n,3", &s);
  check_tensor(gvn, "grad_v_new", at::kDouble, "n,3", &s);
  check_tensor(vn, "v_new", at::kDouble, "n,3", &s);
  auto topo = get_topology(topology_key, a);
  const StepParameters p = make_params(a);

  std::vector<at::Tensor> out;
  StepGradients g;
  bool any = false;
  size_t slot = 0;
#define DC_GRAD_0(name)
#define DC_GRAD_1(name)                                                            \
  {                                                                                \
    TORCH_CHECK(slot < output_mask.size(), "output_mask has too few entries");     \
    const bool want = output_mask[slot++];                                         \
    out.push_back(want ? at::zeros_like(a.name) : at::empty({0}, a.x.options()));  \
    g.name = want && out.back().numel() ? out.back().data_ptr<double>() : nullptr; \
    any = any || want;                                                             \
  }
#define DC_GRAD(name, diff, kind, ctype, shape, check, doc) DC_GRAD_##diff(name)
  DC_STEP_TENSORS(DC_GRAD)
#undef DC_GRAD
#undef DC_GRAD_1
#undef DC_GRAD_0
  TORCH_CHECK(slot == output_mask.size(), "output_mask must have ", slot, " entries, got ",
              output_mask.size());
  if (!p.geometry_x) g.geometry_x = nullptr;
  if (!any) return out;
  std::shared_ptr<StepFactor> L = find_factor(factor_id.item<int64_t>());
  SolveCounts counts;
  try {
    implicit_step_backward(*topo, p, a.x.data_ptr<double>(), a.v.data_ptr<double>(),
                           vn.data_ptr<double>(), gxn.data_ptr<double>(), gvn.data_ptr<double>(),
                           L.get(), g, torch_parallel_for(), &counts);
  } catch (const std::exception& e) {
    TORCH_CHECK(false, "implicit_step_backward: ", e.what());
  }
  solver_totals(true) += counts;
  return out;
}

std::vector<double> implicit_step_profile_op(DC_STEP_PARAMS int64_t repeats) {
  DC_MAKE_ARGS;
  TORCH_CHECK(repeats >= 1, "repeats must be at least 1, got ", repeats);
  auto topo = get_topology(topology_key, a);
  const StepParameters p = make_params(a);
  double s[3];
  try {
    implicit_step_profile(*topo, p, a.x.data_ptr<double>(), a.v.data_ptr<double>(),
                          static_cast<int>(repeats), s, torch_parallel_for());
  } catch (const std::exception& e) {
    TORCH_CHECK(false, "implicit_step_profile: ", e.what());
  }
  return {s[0], s[1], s[2]};
}

// The step's inputs for Python: tensor names, which are differentiable, scalar names, the
// tensors' shapes as the table writes them ("M,6,4") and the scalars' schema types ("float",
// "int").
std::tuple<std::vector<std::string>, std::vector<int64_t>, std::vector<std::string>,
           std::vector<std::string>, std::vector<std::string>>
implicit_step_inputs() {
  std::vector<std::string> names, scalars, shapes, scalar_types;
  std::vector<int64_t> diff;
#define DC_NAME_TENSOR(name, d, kind, ctype, shape, check, doc) \
  names.push_back(#name), diff.push_back(d), shapes.push_back(shape);
#define DC_NAME_SCALAR(name, ctype, stype, kind, check, doc) \
  scalars.push_back(#name), scalar_types.push_back(stype);
  DC_STEP_TENSORS(DC_NAME_TENSOR)
  DC_STEP_SCALARS(DC_NAME_SCALAR)
#undef DC_NAME_TENSOR
#undef DC_NAME_SCALAR
  return {names, diff, scalars, shapes, scalar_types};
}

// Each tensor input's check and doc, in the order of implicit_step_inputs (Python derives the
// parameters' value rules and docs from them: diffcloth/validation.py, diffcloth/state.py).
std::tuple<std::vector<std::string>, std::vector<std::string>> implicit_step_input_docs() {
  std::vector<std::string> checks, docs;
#define DC_DOC_TENSOR(name, d, kind, ctype, shape, check, doc) \
  checks.push_back(#check), docs.push_back(doc);
  DC_STEP_TENSORS(DC_DOC_TENSOR)
#undef DC_DOC_TENSOR
  return {checks, docs};
}

// The bits of model_flags for Python: names, bits and what each means.
std::tuple<std::vector<std::string>, std::vector<int64_t>, std::vector<std::string>>
implicit_step_model_flags() {
  std::vector<std::string> names, docs;
  std::vector<int64_t> bits;
#define DC_NAME_FLAG(name, bit, doc) \
  names.push_back(#name), bits.push_back(bit), docs.push_back(doc);
  DC_MODEL_FLAGS(DC_NAME_FLAG)
#undef DC_NAME_FLAG
  return {names, bits, docs};
}

}  // namespace

SolveCounts& solver_totals(bool backward) {
  thread_local SolveCounts totals[2];
  return totals[backward ? 1 : 0];
}

TORCH_LIBRARY_IMPL(diffcloth, CPU, m) {
  m.impl("implicit_step_profile", &implicit_step_profile_op);
  m.impl("implicit_step", &implicit_step);
  m.impl("implicit_step_backward", &implicit_step_backward_impl);
}

TORCH_LIBRARY_IMPL(diffcloth, CompositeExplicitAutograd, m) {
  m.impl("release_topology", &release_topology);
  m.impl("implicit_step_inputs", &implicit_step_inputs);
  m.impl("implicit_step_input_docs", &implicit_step_input_docs);
  m.impl("implicit_step_model_flags", &implicit_step_model_flags);
  m.impl("implicit_step_energies", &step_energy_names);
  m.impl("implicit_step_last_seconds", &implicit_step_last_seconds);
  m.impl("implicit_step_solver_totals", &implicit_step_solver_totals);
}

}  // namespace diffcloth
