// Torch kernels of the implicit step: argument checks, the topology cache (pattern and CHOLMOD
// analysis, one per mesh) and the registry of factors kept between forward and backward.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/torch.h>

#include <atomic>
#include <cmath>
#include <map>
#include <mutex>

#include "core/implicit_step.h"
#include "ops/step_inputs.h"

namespace diffcloth {
namespace {

// ---- checks ---------------------------------------------------------------------------------
void check_tensor(const at::Tensor& t, const char* name, at::ScalarType dtype,
                  std::initializer_list<int64_t> shape) {
  TORCH_CHECK(t.defined(), name, " is undefined");
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor, got device ", t.device());
  TORCH_CHECK(t.scalar_type() == dtype, name, " must have dtype ", dtype, ", got ", t.scalar_type());
  std::vector<int64_t> want(shape);
  bool ok = t.dim() == static_cast<int64_t>(want.size());
  for (size_t i = 0; ok && i < want.size(); ++i) ok = want[i] < 0 || t.size(i) == want[i];
  if (!ok) {
    std::ostringstream s;
    s << "(";
    for (size_t i = 0; i < want.size(); ++i) s << (i ? ", " : "") << (want[i] < 0 ? std::string("*") : std::to_string(want[i]));
    s << ")";
    TORCH_CHECK(false, name, " must have shape ", s.str(), ", got ", t.sizes());
  }
}

void check_finite(const at::Tensor& t, const char* name) {
  const double* p = t.data_ptr<double>();
  const int64_t n = t.numel();
  for (int64_t i = 0; i < n; ++i)
    TORCH_CHECK(std::isfinite(p[i]), name, " contains a non-finite value (", p[i], ") at flat index ", i);
}

#define DC_FIELD_TENSOR(name, diff, doc) at::Tensor name;
#define DC_FIELD_SCALAR(name, ctype, stype) ctype name;
struct Args {
  DC_STEP_TENSORS(DC_FIELD_TENSOR)
  DC_STEP_SCALARS(DC_FIELD_SCALAR)
};
#undef DC_FIELD_TENSOR
#undef DC_FIELD_SCALAR

void check_args(Args& a) {
  check_tensor(a.x, "x", at::kDouble, {-1, 3});
  const int64_t n = a.x.size(0);
  check_tensor(a.v, "v", at::kDouble, {n, 3});
  check_tensor(a.faces, "faces", at::kLong, {-1, 3});
  const int64_t F = a.faces.size(0);
  check_tensor(a.face_material, "face_material", at::kLong, {F});
  check_tensor(a.dm_inv, "dm_inv", at::kDouble, {F, 2, 2});
  check_tensor(a.face_area, "face_area", at::kDouble, {F});
  check_tensor(a.hinges, "hinges", at::kLong, {-1, 4});
  const int64_t H = a.hinges.size(0);
  check_tensor(a.hinge_material, "hinge_material", at::kLong, {H, 2});
  check_tensor(a.hinge_data, "hinge_data", at::kDouble, {H, 4});
  check_tensor(a.density, "density", at::kDouble, {-1});
  const int64_t M = a.density.size(0);
  TORCH_CHECK(M >= 1, "density must hold at least one material");
  check_tensor(a.stretching, "stretching", at::kDouble, {M, 6, 4});
  check_tensor(a.bending, "bending", at::kDouble, {M, 3, 5});
  check_tensor(a.damping, "damping", at::kDouble, {M});
  check_tensor(a.gravity, "gravity", at::kDouble, {3});
  check_tensor(a.wind_velocity, "wind_velocity", at::kDouble, {3});
  check_tensor(a.wind_density, "wind_density", at::kDouble, {});
  check_tensor(a.wind_drag, "wind_drag", at::kDouble, {});
  check_tensor(a.external_force, "external_force", at::kDouble, {n, 3});
  check_tensor(a.handle_nodes, "handle_nodes", at::kLong, {-1});
  const int64_t K = a.handle_nodes.size(0);
  check_tensor(a.handle_targets, "handle_targets", at::kDouble, {K, 3});
  check_tensor(a.handle_stiffness, "handle_stiffness", at::kDouble, {});
  TORCH_CHECK(a.geometry_x.defined() && a.geometry_x.dim() == 2 &&
                  (a.geometry_x.size(0) == n || a.geometry_x.size(0) == 0),
              "geometry_x must have shape (", n, ", 3) or (0, 3), got ",
              a.geometry_x.defined() ? a.geometry_x.sizes() : at::IntArrayRef{});
  check_tensor(a.geometry_x, "geometry_x", at::kDouble, {-1, 3});
  check_tensor(a.proximity_verts, "proximity_verts", at::kLong, {-1, 4});
  const int64_t P = a.proximity_verts.size(0);
  check_tensor(a.proximity_kind, "proximity_kind", at::kLong, {P});
  check_tensor(a.proximity_stiffness, "proximity_stiffness", at::kDouble, {P});
  TORCH_CHECK(std::isfinite(a.dt) && a.dt > 0.0, "dt must be positive and finite, got ", a.dt);
  TORCH_CHECK(a.model_flags >= 0 &&
                  a.model_flags <= (DC_FLAG_STRETCHING_GRID | DC_FLAG_BENDING_SIGNED |
                                    DC_FLAG_NO_HANDLE_VELOCITY),
              "model_flags must be a combination of the model bits, got ", a.model_flags);
  TORCH_CHECK(std::isfinite(a.projection_thickness) && a.projection_thickness >= 0.0,
              "projection_thickness must be finite and >= 0, got ", a.projection_thickness);
  TORCH_CHECK(std::isfinite(a.friction) && a.friction >= 0.0,
              "friction must be finite and >= 0, got ", a.friction);
  TORCH_CHECK(P == 0 || (std::isfinite(a.repulsion_thickness) && a.repulsion_thickness > 0.0),
              "repulsion_thickness must be positive and finite with proximity constraints, got ",
              a.repulsion_thickness);
#define DC_CONTIGUOUS(name, diff, doc) a.name = a.name.contiguous();
  DC_STEP_TENSORS(DC_CONTIGUOUS)
#undef DC_CONTIGUOUS
  const std::pair<const at::Tensor*, const char*> finite[] = {
      {&a.x, "x"},
      {&a.v, "v"},
      {&a.density, "density"},
      {&a.stretching, "stretching"},
      {&a.bending, "bending"},
      {&a.damping, "damping"},
      {&a.gravity, "gravity"},
      {&a.wind_velocity, "wind_velocity"},
      {&a.wind_density, "wind_density"},
      {&a.wind_drag, "wind_drag"},
      {&a.external_force, "external_force"},
      {&a.handle_targets, "handle_targets"},
      {&a.handle_stiffness, "handle_stiffness"},
      {&a.geometry_x, "geometry_x"},
      {&a.proximity_stiffness, "proximity_stiffness"}};
  for (const auto& [t, name] : finite) check_finite(*t, name);
  const int64_t* pv = a.proximity_verts.data_ptr<int64_t>();
  const int64_t* pk = a.proximity_kind.data_ptr<int64_t>();
  const double* ps = a.proximity_stiffness.data_ptr<double>();
  for (int64_t c = 0; c < P; ++c) {
    for (int k = 0; k < 4; ++k)
      TORCH_CHECK(pv[4 * c + k] >= 0 && pv[4 * c + k] < n, "proximity_verts[", c, "] has vertex index ",
                  pv[4 * c + k], " out of range [0, ", n, ")");
    for (int k = 0; k < 4; ++k)
      for (int l = k + 1; l < 4; ++l)
        TORCH_CHECK(pv[4 * c + k] != pv[4 * c + l], "proximity_verts[", c, "] repeats vertex ", pv[4 * c + k]);
    TORCH_CHECK(pk[c] == 0 || pk[c] == 1, "proximity_kind[", c, "] must be 0 (VF) or 1 (EE), got ", pk[c]);
    TORCH_CHECK(ps[c] >= 0.0, "proximity_stiffness[", c, "] must be >= 0, got ", ps[c]);
  }
  const double* d = a.density.data_ptr<double>();
  for (int64_t m = 0; m < M; ++m) TORCH_CHECK(d[m] > 0.0, "density must be positive, got ", d[m], " for material ", m);
  const double* dmp = a.damping.data_ptr<double>();
  for (int64_t m = 0; m < M; ++m) TORCH_CHECK(dmp[m] >= 0.0, "damping must be non-negative, got ", dmp[m], " for material ", m);
  const int64_t* hn = a.handle_nodes.data_ptr<int64_t>();
  for (int64_t k = 0; k < K; ++k)
    TORCH_CHECK(hn[k] >= 0 && hn[k] < n, "handle_nodes[", k, "] = ", hn[k], " is out of range [0, ", n, ")");
  TORCH_CHECK(a.handle_stiffness.item<double>() >= 0.0, "handle_stiffness must be non-negative");
}

// ---- topology cache -------------------------------------------------------------------------
std::mutex g_topo_mutex;
struct CachedTopology {
  std::shared_ptr<ClothTopology> topology;
  double fingerprint;
};
std::map<int64_t, CachedTopology> g_topologies;

// A cheap checksum of the static inputs, so that a key reused for other data is caught.
double topology_fingerprint(const Args& a) {
  double s = 0.0;
  auto add = [&s](const at::Tensor& t, double w) {
    if (t.scalar_type() == at::kLong) {
      const int64_t* p = t.data_ptr<int64_t>();
      for (int64_t k = 0; k < t.numel(); ++k) s += w * static_cast<double>(p[k]) * (1 + k % 7);
    } else {
      const double* p = t.data_ptr<double>();
      for (int64_t k = 0; k < t.numel(); ++k) s += w * p[k] * (1 + k % 7);
    }
  };
  add(a.faces, 1.0), add(a.face_material, 3.0), add(a.dm_inv, 5.0), add(a.face_area, 7.0);
  add(a.hinges, 11.0), add(a.hinge_material, 13.0), add(a.hinge_data, 17.0);
  return s;
}

std::shared_ptr<ClothTopology> build_topology(const Args& a) {
  check_finite(a.dm_inv, "dm_inv");
  check_finite(a.face_area, "face_area");
  check_finite(a.hinge_data, "hinge_data");
  auto t = std::make_shared<ClothTopology>();
  const int64_t n = a.x.size(0), F = a.faces.size(0), H = a.hinges.size(0), M = a.density.size(0);
  t->num_vertices = n, t->num_faces = F, t->num_hinges = H;
  const int64_t* fp = a.faces.data_ptr<int64_t>();
  t->faces.assign(fp, fp + 3 * F);
  for (int64_t k = 0; k < 3 * F; ++k)
    TORCH_CHECK(t->faces[k] >= 0 && t->faces[k] < n, "faces[", k / 3, "] has vertex index ", t->faces[k], " out of range [0, ", n, ")");
  const int64_t* fm = a.face_material.data_ptr<int64_t>();
  t->face_material.assign(fm, fm + F);
  for (int64_t f = 0; f < F; ++f)
    TORCH_CHECK(fm[f] >= 0 && fm[f] < M, "face_material[", f, "] = ", fm[f], " is out of range [0, ", M, ")");
  const double* dm = a.dm_inv.data_ptr<double>();
  const double* ar = a.face_area.data_ptr<double>();
  t->face_du.resize(3 * F), t->face_dv.resize(3 * F), t->face_area.assign(ar, ar + F);
  for (int64_t f = 0; f < F; ++f) {
    const double d00 = dm[4 * f], d01 = dm[4 * f + 1], d10 = dm[4 * f + 2], d11 = dm[4 * f + 3];
    TORCH_CHECK(std::isfinite(d00 + d01 + d10 + d11) && ar[f] > 0.0, "face ", f, " has a degenerate rest shape (area ", ar[f], ")");
    t->face_du[3 * f] = -(d00 + d10), t->face_du[3 * f + 1] = d00, t->face_du[3 * f + 2] = d10;
    t->face_dv[3 * f] = -(d01 + d11), t->face_dv[3 * f + 1] = d01, t->face_dv[3 * f + 2] = d11;
  }
  const int64_t* hp = a.hinges.data_ptr<int64_t>();
  t->hinges.assign(hp, hp + 4 * H);
  for (int64_t k = 0; k < 4 * H; ++k)
    TORCH_CHECK(t->hinges[k] >= 0 && t->hinges[k] < n, "hinges[", k / 4, "] has vertex index ", t->hinges[k], " out of range");
  const int64_t* hm = a.hinge_material.data_ptr<int64_t>();
  t->hinge_material.assign(hm, hm + 2 * H);
  for (int64_t k = 0; k < 2 * H; ++k)
    TORCH_CHECK(hm[k] >= 0 && hm[k] < M, "hinge_material has material index ", hm[k], " out of range [0, ", M, ")");
  const double* hd = a.hinge_data.data_ptr<double>();
  t->hinge_coeff.resize(H), t->hinge_kappa.resize(H), t->hinge_bias.resize(H), t->hinge_theta0.resize(H);
  for (int64_t h = 0; h < H; ++h) {
    t->hinge_coeff[h] = hd[4 * h], t->hinge_kappa[h] = hd[4 * h + 1];
    t->hinge_bias[h] = hd[4 * h + 2], t->hinge_theta0[h] = hd[4 * h + 3];
  }
  try {
    t->finalize();
  } catch (const std::exception& e) {
    TORCH_CHECK(false, "could not set up the step's linear system: ", e.what());
  }
  return t;
}

std::shared_ptr<ClothTopology> get_topology(int64_t key, const Args& a) {
  {
    std::lock_guard<std::mutex> lock(g_topo_mutex);
    auto it = g_topologies.find(key);
    if (it != g_topologies.end()) {
      const auto& t = it->second.topology;
      TORCH_CHECK(t->num_vertices == a.x.size(0) && t->num_faces == a.faces.size(0) &&
                      t->num_hinges == a.hinges.size(0) &&
                      it->second.fingerprint == topology_fingerprint(a),
                  "topology_key ", key, " was registered for another mesh or rest shape");
      return t;
    }
  }
  auto t = build_topology(a);
  std::lock_guard<std::mutex> lock(g_topo_mutex);
  if (key >= 0) g_topologies[key] = CachedTopology{t, topology_fingerprint(a)};
  return t;
}

// ---- factor registry ------------------------------------------------------------------------
std::mutex g_factor_mutex;
std::map<int64_t, std::shared_ptr<CholeskyFactor>> g_factors;
int64_t g_factor_bytes = 0;
int64_t g_factor_limit = int64_t(4) << 30;
int64_t g_next_factor = 0;

int64_t store_factor(std::shared_ptr<CholeskyFactor> L) {
  std::lock_guard<std::mutex> lock(g_factor_mutex);
  const int64_t bytes = L->bytes();
  if (g_factor_bytes + bytes > g_factor_limit) return -1;  // the backward will refactor
  const int64_t id = g_next_factor++;
  g_factor_bytes += bytes;
  g_factors[id] = std::move(L);
  return id;
}

std::shared_ptr<CholeskyFactor> find_factor(int64_t id) {
  std::lock_guard<std::mutex> lock(g_factor_mutex);
  auto it = g_factors.find(id);
  return it == g_factors.end() ? nullptr : it->second;
}

void release_factor(const at::Tensor& id_tensor) {
  const int64_t id = id_tensor.item<int64_t>();
  std::lock_guard<std::mutex> lock(g_factor_mutex);
  auto it = g_factors.find(id);
  if (it == g_factors.end()) return;
  g_factor_bytes -= it->second->bytes();
  g_factors.erase(it);
}

void release_topology(int64_t key) {
  std::lock_guard<std::mutex> lock(g_topo_mutex);
  g_topologies.erase(key);
}

std::vector<int64_t> factor_memory() {
  std::lock_guard<std::mutex> lock(g_factor_mutex);
  return {g_factor_bytes, static_cast<int64_t>(g_factors.size()), g_factor_limit};
}

void set_factor_memory_limit(int64_t bytes) {
  TORCH_CHECK(bytes >= 0, "the factor memory limit must be non-negative, got ", bytes);
  std::lock_guard<std::mutex> lock(g_factor_mutex);
  g_factor_limit = bytes;
}

// ---- kernels --------------------------------------------------------------------------------
ParallelFor torch_parallel_for() {
  return [](int64_t n, const std::function<void(int64_t, int64_t)>& fn) {
    at::parallel_for(0, n, 64, fn);
  };
}

StepParameters make_params(const Args& a) {
  StepParameters p;
  p.num_materials = a.density.size(0);
  p.density = a.density.data_ptr<double>();
  p.stretching = a.stretching.data_ptr<double>();
  p.bending = a.bending.data_ptr<double>();
  p.damping = a.damping.data_ptr<double>();
  for (int q = 0; q < 3; ++q) {
    p.gravity[q] = a.gravity.data_ptr<double>()[q];
    p.wind_velocity[q] = a.wind_velocity.data_ptr<double>()[q];
  }
  p.wind_density = a.wind_density.item<double>();
  p.wind_drag = a.wind_drag.item<double>();
  p.external_force = a.external_force.data_ptr<double>();
  p.num_handles = a.handle_nodes.size(0);
  p.handle_nodes = a.handle_nodes.data_ptr<int64_t>();
  p.handle_targets = a.handle_targets.data_ptr<double>();
  p.handle_stiffness = a.handle_stiffness.item<double>();
  p.dt = a.dt;
  p.num_threads = at::get_num_threads();
  p.stretching_grid = (a.model_flags & DC_FLAG_STRETCHING_GRID) != 0;
  p.bending_signed = (a.model_flags & DC_FLAG_BENDING_SIGNED) != 0;
  p.handle_velocity = (a.model_flags & DC_FLAG_NO_HANDLE_VELOCITY) == 0;
  p.geometry_x = a.geometry_x.size(0) > 0 ? a.geometry_x.data_ptr<double>() : nullptr;
  p.num_proximity = a.proximity_verts.size(0);
  p.proximity_verts = a.proximity_verts.data_ptr<int64_t>();
  p.proximity_kind = a.proximity_kind.data_ptr<int64_t>();
  p.proximity_stiffness = a.proximity_stiffness.data_ptr<double>();
  p.repulsion_thickness = a.repulsion_thickness;
  p.projection_thickness = a.projection_thickness;
  p.friction = a.friction;
  return p;
}

#define DC_INIT_TENSOR(name, diff, doc) name,
#define DC_INIT_SCALAR(name, ctype, stype) name,
#define DC_MAKE_ARGS                                                           \
  Args a{DC_STEP_TENSORS(DC_INIT_TENSOR) DC_STEP_SCALARS(DC_INIT_SCALAR)}; \
  check_args(a)

std::tuple<at::Tensor, at::Tensor, at::Tensor> implicit_step(DC_STEP_PARAMS bool keep_factor) {
  DC_MAKE_ARGS;
  auto topo = get_topology(topology_key, a);
  const StepParameters p = make_params(a);
  at::Tensor x_new = at::empty_like(a.x), v_new = at::empty_like(a.v);
  std::shared_ptr<CholeskyFactor> L;
  try {
    implicit_step_forward(*topo, p, a.x.data_ptr<double>(), a.v.data_ptr<double>(),
                          x_new.data_ptr<double>(), v_new.data_ptr<double>(),
                          keep_factor ? &L : nullptr, torch_parallel_for());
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
  return {x_new, v_new, at::full({}, id, at::kLong)};
}

// Gradients of the differentiable inputs, in declaration order.
std::vector<at::Tensor> implicit_step_backward_impl(const at::Tensor& grad_x_new,
                                                    const at::Tensor& grad_v_new,
                                                    const at::Tensor& v_new, DC_STEP_PARAMS
                                                    const at::Tensor& factor_id,
                                                    const c10::List<bool>& output_mask) {
  DC_MAKE_ARGS;
  const int64_t n = a.x.size(0);
  at::Tensor gxn = grad_x_new.defined() ? grad_x_new.contiguous() : at::zeros_like(a.x);
  at::Tensor gvn = grad_v_new.defined() ? grad_v_new.contiguous() : at::zeros_like(a.x);
  check_tensor(gxn, "grad_x_new", at::kDouble, {n, 3});
  check_tensor(gvn, "grad_v_new", at::kDouble, {n, 3});
  check_tensor(v_new, "v_new", at::kDouble, {n, 3});
  at::Tensor vn = v_new.contiguous();
  auto topo = get_topology(topology_key, a);
  const StepParameters p = make_params(a);

  std::vector<at::Tensor> out;
  StepGradients g;
  bool any = false;
  size_t slot = 0;
#define DC_GRAD_0(name)
#define DC_GRAD_1(name)                                                                      \
  {                                                                                          \
    TORCH_CHECK(slot < output_mask.size(), "output_mask has too few entries");               \
    const bool want = output_mask[slot++];                                                   \
    out.push_back(want ? at::zeros_like(a.name) : at::empty({0}, a.x.options()));            \
    g.name = want && out.back().numel() ? out.back().data_ptr<double>() : nullptr;           \
    any = any || want;                                                                       \
  }
#define DC_GRAD(name, diff, doc) DC_GRAD_##diff(name)
  DC_STEP_TENSORS(DC_GRAD)
#undef DC_GRAD
#undef DC_GRAD_1
#undef DC_GRAD_0
  TORCH_CHECK(slot == output_mask.size(), "output_mask must have ", slot, " entries, got ",
              output_mask.size());
  if (!p.geometry_x) g.geometry_x = nullptr;
  if (!any) return out;
  std::shared_ptr<CholeskyFactor> L = find_factor(factor_id.item<int64_t>());
  try {
    implicit_step_backward(*topo, p, a.x.data_ptr<double>(), a.v.data_ptr<double>(),
                           vn.data_ptr<double>(), gxn.data_ptr<double>(), gvn.data_ptr<double>(),
                           L.get(), g, torch_parallel_for());
  } catch (const std::exception& e) {
    TORCH_CHECK(false, "implicit_step_backward: ", e.what());
  }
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

// The step's inputs for Python: tensor names, which are differentiable, scalar names.
std::tuple<std::vector<std::string>, std::vector<int64_t>, std::vector<std::string>>
implicit_step_inputs() {
  std::vector<std::string> names, scalars;
  std::vector<int64_t> diff;
#define DC_NAME_TENSOR(name, d, doc) names.push_back(#name), diff.push_back(d);
#define DC_NAME_SCALAR(name, ctype, stype) scalars.push_back(#name);
  DC_STEP_TENSORS(DC_NAME_TENSOR)
  DC_STEP_SCALARS(DC_NAME_SCALAR)
#undef DC_NAME_TENSOR
#undef DC_NAME_SCALAR
  return {names, diff, scalars};
}

}  // namespace

TORCH_LIBRARY_IMPL(diffcloth, CPU, m) {
  m.impl("implicit_step_profile", &implicit_step_profile_op);
  m.impl("implicit_step", &implicit_step);
  m.impl("implicit_step_backward", &implicit_step_backward_impl);
}

TORCH_LIBRARY_IMPL(diffcloth, CompositeExplicitAutograd, m) {
  m.impl("release_factor", &release_factor);
  m.impl("release_topology", &release_topology);
  m.impl("factor_memory", &factor_memory);
  m.impl("set_factor_memory_limit", &set_factor_memory_limit);
  m.impl("implicit_step_inputs", &implicit_step_inputs);
}

}  // namespace diffcloth
