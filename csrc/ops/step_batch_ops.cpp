// The batched implicit step: B scenes of one topology in one call. Every input of the tables
// (core/step_inputs.h) but the Topology rows has the batch dimension first ((B, n, 3) states,
// (B, M) densities, (B,) 0-dim values ...); the Topology rows and the scalars are shared. The
// proximity rows are padded to the batch's largest count, P, with `proximity_count` (B,)
// saying how many rows of each scene are its own.
//
// The scenes run as tasks on torch's threads (core/parallel.h's run_tasks over
// ops/torch_parallel.h's loop: the caller and the inter-op pool, torch.get_num_threads() at
// once; not at::parallel_for, whose OpenMP threads spin after the loop and take a core from
// the single steps' CHOLMOD, see torch_parallel.h), each scene's own loops serial and its
// CHOLMOD on one BLAS thread. The scenes share the cached topology's pattern and analysis; its
// solver factorizes behind a lock (one CHOLMOD workspace), so each task leases the topology or,
// when another task holds it, a replica with a workspace of its own (lease_topology,
// core/topology_replica.h): the same ordering, the same factors bit for bit. One factor per
// scene is kept for the backward.
//
// A scene whose factorization fails or whose step produces a non-finite value does not fail
// the batch: its status (implicit_step_batch_statuses) says what happened, its outputs are
// NaN, its message is read by implicit_step_batch_errors and its gradients are zero.
#include <torch/library.h>
#include <torch/torch.h>

#include <cmath>
#include <exception>
#include <string>
#include <vector>

#include "core/cholmod_solver.h"
#include "core/implicit_step.h"
#include "ops/factor_registry.h"
#include "ops/step_args.h"
#include "ops/torch_parallel.h"

namespace diffcloth {
namespace {

// A scene's status in the batch: X(name, code, doc).
#define DC_BATCH_STATUS(X)                                                \
  X(ok, 0, "the step succeeded")                                          \
  X(not_positive_definite, 1, "the step matrix is not positive definite") \
  X(non_finite, 2, "the step produced a non-finite position or velocity") \
  X(failed, 3, "the step failed otherwise (the message says how)")
#define DC_STATUS_ENUM(name, code, doc) name = code,
enum BatchStatus : int64_t { DC_BATCH_STATUS(DC_STATUS_ENUM) };
#undef DC_STATUS_ENUM

// Whether a row of the tables carries the batch dimension.
#define DC_BATCHED_State true
#define DC_BATCHED_Topology false
#define DC_BATCHED_Array true
#define DC_BATCHED_Value true

// `t` with the batch size first when `batched` (made contiguous), else as it is.
at::Tensor batched_input(const at::Tensor& t, const char* name, bool batched, int64_t B,
                         const char* shape, const char* op) {
  TORCH_CHECK(t.defined(), op, ": ", name, " is undefined");
  if (!batched) return t;
  TORCH_CHECK(t.dim() >= 1 && t.size(0) == B, op, ": ", name,
              " must have the batch size first, shape (B", *shape ? ", " : "", shape,
              ") with B = ", B, " (the first dimension of x), got ", t.sizes());
  return t.is_contiguous() ? t : t.contiguous();
}

// Each scene's arguments (checked): slices of the batched inputs, the shared ones as they are.
#define DC_BATCH_TENSOR(name, diff, kind, ctype, shape, check, doc) \
  const at::Tensor name##_all = batched_input(name, #name, DC_BATCHED_##kind, B, shape, op);
#define DC_SLICE_TENSOR(name, diff, kind, ctype, shape, check, doc) \
  s.name = DC_BATCHED_##kind ? name##_all.select(0, b) : name##_all;
#define DC_COPY_SCALAR(name, ctype, stype, kind, check, doc) s.name = name;
std::vector<Args> scene_args(DC_STEP_PARAMS const at::Tensor& proximity_count, const char* op) {
  TORCH_CHECK(x.dim() == 3 && x.size(0) >= 1, op, ": x must have shape (B, n, 3) with B >= 1, got ",
              x.sizes());
  const int64_t B = x.size(0);
  DC_STEP_TENSORS(DC_BATCH_TENSOR)
  TORCH_CHECK(proximity_count.dim() == 1 && proximity_count.size(0) == B &&
                  proximity_count.scalar_type() == at::kLong,
              op, ": proximity_count must be an int64 tensor of shape (", B, ",), got ",
              proximity_count.scalar_type(), " ", proximity_count.sizes());
  TORCH_CHECK(proximity_verts_all.dim() >= 2, op, ": proximity_verts must have shape (B, P, 4)");
  const int64_t P = proximity_verts_all.size(1);
  const at::Tensor counts = proximity_count.contiguous();
  const int64_t* count = counts.data_ptr<int64_t>();
  std::vector<Args> scenes(B);
  // Scene b's slices, checked; "" or what is wrong. Scene 0 first, alone (the mesh's values
  // are checked with it), then the others as tasks on torch's threads.
  auto prepare = [&](int64_t b) -> std::string {
    // The slices are the kernel's own: no autograd view records (each scene's step would
    // build and free some thirty of them).
    const at::AutoDispatchBelowADInplaceOrView below_views;
    Args& s = scenes[b];
    DC_STEP_TENSORS(DC_SLICE_TENSOR)
    DC_STEP_SCALARS(DC_COPY_SCALAR)
    if (count[b] < 0 || count[b] > P)
      return std::string(op) + ": proximity_count[" + std::to_string(b) +
             "] = " + std::to_string(count[b]) + " is outside [0, " + std::to_string(P) +
             "] (P, the proximity rows of each scene)";
    if (count[b] < P && s.proximity_kind.dim() >= 1 && s.proximity_stiffness.dim() >= 1) {
      s.proximity_verts = s.proximity_verts.narrow(0, 0, count[b]);
      s.proximity_kind = s.proximity_kind.narrow(0, 0, count[b]);
      s.proximity_stiffness = s.proximity_stiffness.narrow(0, 0, count[b]);
    }
    try {
      check_args(s, b == 0);  // the mesh's values once: every scene shares scene 0's tensors
    } catch (const c10::Error& e) {
      return std::string(op) + ": scene " + std::to_string(b) + ": " + e.msg();
    }
    return "";
  };
  std::vector<std::string> errors(B);
  errors[0] = prepare(0);
  TORCH_CHECK(errors[0].empty(), errors[0]);
  run_tasks(torch_parallel_for(), B - 1, [&](int64_t k) {
    try {
      errors[k + 1] = prepare(k + 1);
    } catch (const std::exception& e) {
      errors[k + 1] = std::string(op) + ": scene " + std::to_string(k + 1) + ": " + e.what();
    }
  });
  for (int64_t b = 1; b < B; ++b) TORCH_CHECK(errors[b].empty(), errors[b]);
  return scenes;
}
#undef DC_BATCH_TENSOR
#undef DC_SLICE_TENSOR
#undef DC_COPY_SCALAR

// Each scene's parameters, its own loops serial (the batch runs the scenes in parallel).
std::vector<StepParameters> scene_params(const std::vector<Args>& scenes) {
  std::vector<StepParameters> params;
  for (const Args& s : scenes) params.push_back(make_params(s));
  return params;
}

// Runs task(b, topology) for every scene on torch's threads, each with a leased topology.
// `task` must not throw.
void for_each_scene(int64_t B, int64_t key, const std::shared_ptr<ClothTopology>& primary,
                    std::vector<std::string>* errors,
                    const std::function<void(int64_t, const ClothTopology&)>& task) {
  run_tasks(torch_parallel_for(), B, [&](int64_t b) {
    std::shared_ptr<ClothTopology> topo;
    try {
      topo = lease_topology(key, primary);
    } catch (const std::exception& e) {
      (*errors)[b] = std::string("could not replicate the topology: ") + e.what();
      return;
    }
    task(b, *topo);
    return_topology(key, primary, std::move(topo));
  });
}

// The messages of this thread's last batched forward step, one per scene ("" where it
// succeeded), and its seconds per scene (implicit_step_batch_last_seconds).
thread_local std::vector<std::string> g_batch_errors;
thread_local std::vector<double> g_batch_seconds;

std::vector<std::string> implicit_step_batch_errors() { return g_batch_errors; }
std::vector<double> implicit_step_batch_last_seconds() { return g_batch_seconds; }

std::vector<std::string> implicit_step_batch_statuses() {
  std::vector<std::string> names;
#define DC_STATUS_NAME(name, code, doc) names.push_back(#name);
  DC_BATCH_STATUS(DC_STATUS_NAME)
#undef DC_STATUS_NAME
  return names;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> implicit_step_batch(
    DC_STEP_PARAMS const at::Tensor& proximity_count, bool keep_factor) {
#define DC_PASS_TENSOR(name, diff, kind, ctype, shape, check, doc) name,
#define DC_PASS_SCALAR(name, ctype, stype, kind, check, doc) name,
#define DC_PASS_ALL DC_STEP_TENSORS(DC_PASS_TENSOR) DC_STEP_SCALARS(DC_PASS_SCALAR)
  const std::vector<Args> scenes = scene_args(DC_PASS_ALL proximity_count, "implicit_step_batch");
  const int64_t B = static_cast<int64_t>(scenes.size()), nd = 3 * x.size(1);
  auto primary = get_topology(topology_key, scenes[0]);
  const std::vector<StepParameters> params = scene_params(scenes);
  const at::TensorOptions f64 = at::TensorOptions().dtype(at::kDouble);
  at::Tensor x_new = at::empty({B, x.size(1), 3}, f64), v_new = at::empty({B, x.size(1), 3}, f64);
  double* xn = x_new.data_ptr<double>();
  double* vn = v_new.data_ptr<double>();
  std::vector<std::shared_ptr<StepFactor>> factors(B);
  std::vector<NewtonReport> reports(B);
  std::vector<int64_t> status(B, ok);
  std::vector<std::string> errors(B);
  for_each_scene(B, topology_key, primary, &errors, [&](int64_t b, const ClothTopology& topo) {
    double *xb = xn + b * nd, *vb = vn + b * nd;
    try {
      implicit_step_forward(topo, params[b], scenes[b].x.data_ptr<double>(),
                            scenes[b].v.data_ptr<double>(), xb, vb,
                            keep_factor ? &factors[b] : nullptr, serial_loop, &reports[b], b);
      for (int64_t k = 0; k < nd && status[b] == ok; ++k)
        if (!std::isfinite(xb[k]) || !std::isfinite(vb[k])) {
          status[b] = non_finite;
          errors[b] = "the step produced a non-finite position or velocity (vertex " +
                      std::to_string(k / 3) +
                      "); the step is too large for this stiffness or the state is degenerate: "
                      "reduce dt";
        }
    } catch (const NotPositiveDefinite& e) {
      status[b] = not_positive_definite, errors[b] = e.what();
    } catch (const std::exception& e) {
      status[b] = failed, errors[b] = e.what();
    }
  });
  const int64_t E = static_cast<int64_t>(step_energy_names().size());
  at::Tensor ids = at::full({B}, -1, at::kLong), codes = at::empty({B}, at::kLong);
  at::Tensor info = at::zeros({B, 4 + E}, f64);
  int64_t* idp = ids.data_ptr<int64_t>();
  int64_t* cp = codes.data_ptr<int64_t>();
  g_batch_seconds.assign(static_cast<size_t>(B * (3 + E)), 0.0);
  for (int64_t b = 0; b < B; ++b) {
    if (status[b] == ok && !errors[b].empty()) status[b] = failed;  // the lease failed
    cp[b] = status[b];
    if (status[b] != ok) {
      x_new[b].fill_(NAN), v_new[b].fill_(NAN);
      factors[b].reset();
    } else if (factors[b]) {
      idp[b] = store_factor(std::move(factors[b]));
    }
    const NewtonReport& r = reports[b];
    double* ip = info.data_ptr<double>() + b * (4 + E);
    ip[0] = static_cast<double>(r.iterations), ip[1] = r.residual;
    ip[2] = static_cast<double>(r.contact_pairs),
    ip[3] = static_cast<double>(r.contact_friction_pairs);
    double* sp = g_batch_seconds.data() + b * (3 + E);
    sp[0] = r.factor_seconds, sp[1] = r.solve_seconds, sp[2] = r.contact_seconds;
    solver_totals(false) += r.solver;
    for (int64_t e = 0; e < E && e < static_cast<int64_t>(r.energy_elements.size()); ++e)
      ip[4 + e] = static_cast<double>(r.energy_elements[e]), sp[3 + e] = r.energy_seconds[e];
  }
  g_batch_errors = errors;
  return {x_new, v_new, ids, info, codes};
}

// Gradients of the differentiable inputs, in declaration order, each with the batch dimension
// first (zero where not reached, and for the scenes whose forward failed: v_new non-finite).
std::vector<at::Tensor> implicit_step_batch_backward(
    const at::Tensor& grad_x_new, const at::Tensor& grad_v_new, const at::Tensor& v_new,
    DC_STEP_PARAMS const at::Tensor& proximity_count, const at::Tensor& factor_ids,
    const c10::List<bool>& output_mask) {
  const char* op = "implicit_step_batch_backward";
  const std::vector<Args> scenes = scene_args(DC_PASS_ALL proximity_count, op);
  const int64_t B = static_cast<int64_t>(scenes.size()), nd = 3 * x.size(1);
  auto state = [&](const at::Tensor& t, const char* name) {
    TORCH_CHECK(t.defined() && t.scalar_type() == at::kDouble && t.sizes() == x.sizes(), op, ": ",
                name, " must be a float64 tensor of shape ", x.sizes(), ", got ",
                t.defined() ? t.sizes() : at::IntArrayRef{});
    return t.contiguous();
  };
  const at::Tensor gxn = state(grad_x_new, "grad_x_new"), gvn = state(grad_v_new, "grad_v_new");
  const at::Tensor vn = state(v_new, "v_new");
  TORCH_CHECK(
      factor_ids.dim() == 1 && factor_ids.size(0) == B && factor_ids.scalar_type() == at::kLong, op,
      ": factor_ids must be an int64 tensor of shape (", B, ",), got ", factor_ids.sizes());
  auto primary = get_topology(topology_key, scenes[0]);
  const std::vector<StepParameters> params = scene_params(scenes);
  std::vector<at::Tensor> out;
  std::vector<StepGradients> g(B);
  bool any = false;
  size_t slot = 0;
#define DC_GRAD_0(name)
#define DC_GRAD_1(name)                                                                       \
  {                                                                                           \
    TORCH_CHECK(slot < output_mask.size(), op, ": output_mask has too few entries");          \
    const bool want = output_mask[slot++];                                                    \
    out.push_back(want ? at::zeros(name.sizes(), x.options()) : at::empty({0}, x.options())); \
    const int64_t each = out.back().numel() / B;                                              \
    for (int64_t b = 0; b < B; ++b)                                                           \
      g[b].name = want && each ? out.back().data_ptr<double>() + b * each : nullptr;          \
    any = any || want;                                                                        \
  }
#define DC_GRAD(name, diff, kind, ctype, shape, check, doc) DC_GRAD_##diff(name)
  DC_STEP_TENSORS(DC_GRAD)
#undef DC_GRAD
#undef DC_GRAD_1
#undef DC_GRAD_0
  TORCH_CHECK(slot == output_mask.size(), op, ": output_mask must have ", slot, " entries, got ",
              output_mask.size());
  if (!any) return out;
  std::vector<std::shared_ptr<StepFactor>> factors(B);
  std::vector<char> skip(B, 0);
  const at::Tensor ids = factor_ids.contiguous();
  const int64_t* id = ids.data_ptr<int64_t>();
  const double* vp = vn.data_ptr<double>();
  for (int64_t b = 0; b < B; ++b) {
    if (!params[b].geometry_x) g[b].geometry_x = nullptr;
    factors[b] = find_factor(id[b]);
    for (int64_t k = 0; k < nd && !skip[b]; ++k) skip[b] = !std::isfinite(vp[b * nd + k]);
  }
  std::vector<std::string> errors(B);
  std::vector<SolveCounts> counts(B);
  for_each_scene(B, topology_key, primary, &errors, [&](int64_t b, const ClothTopology& topo) {
    if (skip[b]) return;
    try {
      implicit_step_backward(topo, params[b], scenes[b].x.data_ptr<double>(),
                             scenes[b].v.data_ptr<double>(), vp + b * nd,
                             gxn.data_ptr<double>() + b * nd, gvn.data_ptr<double>() + b * nd,
                             factors[b].get(), g[b], serial_loop, &counts[b]);
    } catch (const std::exception& e) {
      errors[b] = e.what();
    }
  });
  for (int64_t b = 0; b < B; ++b) {
    TORCH_CHECK(errors[b].empty(), op, ": scene ", b, ": ", errors[b]);
    solver_totals(true) += counts[b];
  }
  return out;
}
#undef DC_PASS_TENSOR
#undef DC_PASS_SCALAR
#undef DC_PASS_ALL

}  // namespace

TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  // The implicit step of B scenes of one topology (this file's header): the inputs of
  // implicit_step, all but the Topology rows with the batch size first, the proximity rows
  // padded (each scene's count in proximity_count). Returns x', v' (B, n, 3), the (B,) ids of
  // the factors kept (-1: none), the (B, 4 + E) reports (implicit_step's, one row per scene)
  // and the (B,) int64 statuses (implicit_step_batch_statuses; 0: ok).
  m.def("implicit_step_batch(" DC_STEP_SCHEMA
        "Tensor proximity_count, bool keep_factor) -> (Tensor, Tensor, Tensor, Tensor, Tensor)");
  // Its backward: the gradients of the differentiable inputs selected by output_mask, each
  // with the batch size first; unselected outputs are empty tensors.
  m.def(
      "implicit_step_batch_backward(Tensor grad_x_new, Tensor grad_v_new, Tensor "
      "v_new, " DC_STEP_SCHEMA
      "Tensor proximity_count, Tensor factor_ids, bool[] output_mask) -> Tensor[]");
  // The names of the statuses, in the order of their codes.
  m.def("implicit_step_batch_statuses() -> str[]");
  // This thread's last implicit_step_batch: each scene's message ("" where it succeeded) and,
  // scene after scene, its seconds as implicit_step_last_seconds has them.
  m.def("implicit_step_batch_errors() -> str[]");
  m.def("implicit_step_batch_last_seconds() -> float[]");
}

TORCH_LIBRARY_IMPL(diffcloth, CPU, m) {
  m.impl("implicit_step_batch", &implicit_step_batch);
  m.impl("implicit_step_batch_backward", &implicit_step_batch_backward);
}

TORCH_LIBRARY_IMPL(diffcloth, CompositeExplicitAutograd, m) {
  m.impl("implicit_step_batch_statuses", &implicit_step_batch_statuses);
  m.impl("implicit_step_batch_errors", &implicit_step_batch_errors);
  m.impl("implicit_step_batch_last_seconds", &implicit_step_batch_last_seconds);
}

}  // namespace diffcloth
