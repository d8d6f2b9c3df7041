// The implicit step's arguments: checks, conversions and the topology cache (step_args.h).
#include "ops/step_args.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <map>
#include <mutex>
#include <sstream>
#include <string>
#include <vector>

#include "core/proximity.h"
#include "core/topology_replica.h"

namespace diffcloth {
namespace {

// ---- checks ---------------------------------------------------------------------------------
// Splits a shape spec ("n?,3", "M,6,4", "") into its entries.
std::vector<std::string> shape_entries(const char* shape) {
  std::vector<std::string> out;
  std::string cur;
  for (const char* c = shape; *c; ++c) {
    if (*c == ',')
      out.push_back(cur), cur.clear();
    else
      cur += *c;
  }
  if (!cur.empty()) out.push_back(cur);
  return out;
}

std::string shape_text(const std::vector<std::string>& entries, const Sizes& s) {
  std::ostringstream o;
  o << "(";
  for (size_t i = 0; i < entries.size(); ++i) {
    const std::string& e = entries[i];
    o << (i ? ", " : "");
    if (std::isdigit(static_cast<unsigned char>(e[0]))) {
      o << e;
    } else {
      const int64_t bound = s.of[static_cast<unsigned char>(e[0])];
      o << (bound < 0 ? e.substr(0, 1) : std::to_string(bound)) << (e.size() > 1 ? " or 0" : "");
    }
  }
  o << (entries.size() == 1 ? ",)" : ")");
  return o.str();
}

}  // namespace

void check_tensor(at::Tensor& t, const char* name, at::ScalarType dtype, const char* shape,
                  Sizes* s) {
  TORCH_CHECK(t.defined(), name, " is undefined");
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor, got device ", t.device());
  TORCH_CHECK(t.scalar_type() == dtype, name, " must have dtype ", dtype, ", got ",
              t.scalar_type());
  // The entries of the spec read in place (every step checks every input of every scene: no
  // allocation unless the shape is wrong).
  int64_t rank = *shape ? 1 : 0;
  for (const char* c = shape; *c; ++c) rank += *c == ',';
  bool ok = t.dim() == rank;
  const char* e = shape;
  for (int64_t i = 0; ok && i < rank; ++i) {
    const char* end = e;
    while (*end && *end != ',') ++end;
    const int64_t size = t.size(i);
    if (std::isdigit(static_cast<unsigned char>(e[0]))) {
      int64_t fixed = 0;
      for (const char* d = e; d < end; ++d) fixed = 10 * fixed + (*d - '0');
      ok = size == fixed;
    } else {
      int64_t& bound = s->of[static_cast<unsigned char>(e[0])];
      const bool may_be_empty = end - e > 1 && e[1] == '?';
      if (bound < 0 && !may_be_empty) bound = size;
      ok = size == bound || (may_be_empty && size == 0);
    }
    e = *end ? end + 1 : end;
  }
  TORCH_CHECK(ok, name, " must have shape ", shape_text(shape_entries(shape), *s), ", got ",
              t.sizes());
  if (!t.is_contiguous()) t = t.contiguous();
}

namespace {

void check_values(const at::Tensor& t, const char* name, InputCheck check, const Sizes& s) {
  const int64_t count = t.numel();
  if (t.scalar_type() == at::kDouble) {
    const double* p = t.data_ptr<double>();
    for (int64_t i = 0; check != InputCheck::Any && i < count; ++i) {
      TORCH_CHECK(std::isfinite(p[i]), name, " contains a non-finite value (", p[i],
                  ") at flat index ", i);
      TORCH_CHECK(check != InputCheck::Positive || p[i] > 0.0, name, " must be positive, got ",
                  p[i], " at flat index ", i);
      TORCH_CHECK(check != InputCheck::NonNegative || p[i] >= 0.0, name,
                  " must be non-negative, got ", p[i], " at flat index ", i);
    }
    return;
  }
  const int64_t* p = t.data_ptr<int64_t>();
  const int64_t end = check == InputCheck::Vertex     ? s.of['n']
                      : check == InputCheck::Node     ? s.of['n'] + std::max<int64_t>(s.of['O'], 0)
                      : check == InputCheck::Material ? s.of['M']
                      : check == InputCheck::Kind     ? kNumProximityKinds
                                                      : -1;
  for (int64_t i = 0; end >= 0 && i < count; ++i)
    TORCH_CHECK(p[i] >= 0 && p[i] < end, name, " has index ", p[i], " out of range [0, ", end,
                ") at flat index ", i,
                check == InputCheck::Kind ? " (0 VF, 1 EE, 2 PT or 3 SS)" : "");
}

void check_scalar(double value, const char* name, InputCheck check) {
  TORCH_CHECK(check != InputCheck::Positive || (std::isfinite(value) && value > 0.0), name,
              " must be positive and finite, got ", value);
  TORCH_CHECK(check != InputCheck::NonNegative || (std::isfinite(value) && value >= 0.0), name,
              " must be finite and >= 0, got ", value);
}

}  // namespace

#define DC_TOPOLOGY_KIND_State false
#define DC_TOPOLOGY_KIND_Topology true
#define DC_TOPOLOGY_KIND_Array false
#define DC_TOPOLOGY_KIND_Value false
void check_args(Args& a, bool topology_values) {
  Sizes s;
#define DC_CHECK_TENSOR(name, diff, kind, ctype, shape, check, doc)               \
  check_tensor(a.name, #name, c10::CppTypeToScalarType<ctype>::value, shape, &s); \
  if (topology_values || !DC_TOPOLOGY_KIND_##kind)                                \
    check_values(a.name, #name, InputCheck::check, s);
#define DC_CHECK_SCALAR(name, ctype, stype, kind, check, doc) \
  check_scalar(static_cast<double>(a.name), #name, InputCheck::check);
  DC_STEP_TENSORS(DC_CHECK_TENSOR)
  DC_STEP_SCALARS(DC_CHECK_SCALAR)
#undef DC_CHECK_TENSOR
#undef DC_CHECK_SCALAR
  TORCH_CHECK(s.of['M'] >= 1, "density must hold at least one material");
#define DC_FLAG_BIT(name, bit, doc) | (bit)
  constexpr int64_t all_flags = 0 DC_MODEL_FLAGS(DC_FLAG_BIT);
#undef DC_FLAG_BIT
  TORCH_CHECK(a.model_flags >= 0 && (a.model_flags & ~all_flags) == 0,
              "model_flags must be a combination of the model bits (diffcloth.ops.ModelFlag), got ",
              a.model_flags);
  const int64_t P = s.of['P'];
  TORCH_CHECK(P == 0 || (std::isfinite(a.repulsion_thickness) && a.repulsion_thickness > 0.0),
              "repulsion_thickness must be positive and finite with proximity constraints, got ",
              a.repulsion_thickness);
  const int64_t* pv = a.proximity_verts.data_ptr<int64_t>();
  for (int64_t c = 0; c < P; ++c)
    for (int k = 0; k < 4; ++k)
      for (int l = k + 1; l < 4; ++l)
        TORCH_CHECK(pv[4 * c + k] != pv[4 * c + l], "proximity_verts[", c, "] repeats vertex ",
                    pv[4 * c + k]);
  const int64_t n = a.x.size(0);
  for (int64_t c = 0; c < P; ++c)
    TORCH_CHECK(std::min({pv[4 * c], pv[4 * c + 1], pv[4 * c + 2], pv[4 * c + 3]}) < n,
                "proximity_verts[", c, "] holds no cloth vertex (all indices >= ", n, ")");
}

// ---- topology cache -------------------------------------------------------------------------
namespace {

std::mutex g_topo_mutex;
struct CachedTopology {
  std::shared_ptr<ClothTopology> topology;
  double fingerprint;
  // the topology and its replicas that no thread of a batched step holds (lease_topology)
  std::vector<std::shared_ptr<ClothTopology>> idle;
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

// The static inputs, checked by check_args, as the core's topology.
std::shared_ptr<ClothTopology> build_topology(const Args& a) {
  auto t = std::make_shared<ClothTopology>();
  const int64_t F = a.faces.size(0), H = a.hinges.size(0);
  t->num_vertices = a.x.size(0), t->num_faces = F, t->num_hinges = H;
  const int64_t* fp = a.faces.data_ptr<int64_t>();
  t->faces.assign(fp, fp + 3 * F);
  const int64_t* fm = a.face_material.data_ptr<int64_t>();
  t->face_material.assign(fm, fm + F);
  const double* dm = a.dm_inv.data_ptr<double>();
  const double* ar = a.face_area.data_ptr<double>();
  t->face_du.resize(3 * F), t->face_dv.resize(3 * F), t->face_area.assign(ar, ar + F);
  for (int64_t f = 0; f < F; ++f) {
    const double d00 = dm[4 * f], d01 = dm[4 * f + 1], d10 = dm[4 * f + 2], d11 = dm[4 * f + 3];
    TORCH_CHECK(ar[f] > 0.0, "face ", f, " has a degenerate rest shape (area ", ar[f], ")");
    t->face_du[3 * f] = -(d00 + d10), t->face_du[3 * f + 1] = d00, t->face_du[3 * f + 2] = d10;
    t->face_dv[3 * f] = -(d01 + d11), t->face_dv[3 * f + 1] = d01, t->face_dv[3 * f + 2] = d11;
  }
  const int64_t* hp = a.hinges.data_ptr<int64_t>();
  t->hinges.assign(hp, hp + 4 * H);
  const int64_t* hm = a.hinge_material.data_ptr<int64_t>();
  t->hinge_material.assign(hm, hm + 2 * H);
  const double* hd = a.hinge_data.data_ptr<double>();
  t->hinge_coeff.resize(H), t->hinge_kappa.resize(H), t->hinge_bias.resize(H),
      t->hinge_theta0.resize(H);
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

}  // namespace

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
  if (key >= 0) g_topologies[key] = CachedTopology{t, topology_fingerprint(a), {t}};
  return t;
}

void release_topology(int64_t key) {
  std::lock_guard<std::mutex> lock(g_topo_mutex);
  g_topologies.erase(key);
}

std::shared_ptr<ClothTopology> lease_topology(int64_t key,
                                              const std::shared_ptr<ClothTopology>& primary) {
  {
    std::lock_guard<std::mutex> lock(g_topo_mutex);
    auto it = g_topologies.find(key);
    if (it != g_topologies.end() && it->second.topology == primary && !it->second.idle.empty()) {
      auto t = std::move(it->second.idle.back());
      it->second.idle.pop_back();
      return t;
    }
  }
  return replicate_topology(*primary);  // outside the lock: copies the analysis
}

void return_topology(int64_t key, const std::shared_ptr<ClothTopology>& primary,
                     std::shared_ptr<ClothTopology> leased) {
  std::lock_guard<std::mutex> lock(g_topo_mutex);
  auto it = g_topologies.find(key);
  if (it != g_topologies.end() && it->second.topology == primary)
    it->second.idle.push_back(std::move(leased));
}

// ---- parameters -----------------------------------------------------------------------------
#define DC_CONVERT_State(name, ctype)
#define DC_CONVERT_Topology(name, ctype)
#define DC_CONVERT_Array(name, ctype) p.name = a.name.numel() ? a.name.data_ptr<ctype>() : nullptr;
// a 0-dim tensor of ctype, checked (check_args): its one value, read without a dispatch
#define DC_CONVERT_Value(name, ctype) p.name = *a.name.data_ptr<ctype>();
#define DC_CONVERT_Param(name, ctype) p.name = a.name;
#define DC_CONVERT_Op(name, ctype)
#define DC_CONVERT_TENSOR(name, diff, kind, ctype, shape, check, doc) DC_CONVERT_##kind(name, ctype)
#define DC_CONVERT_SCALAR(name, ctype, stype, kind, check, doc) DC_CONVERT_##kind(name, ctype)
StepParameters make_params(const Args& a) {
  StepParameters p;
  DC_STEP_TENSORS(DC_CONVERT_TENSOR)
  DC_STEP_SCALARS(DC_CONVERT_SCALAR)
  p.num_materials = a.density.size(0);
  p.num_handles = a.handle_nodes.size(0);
  p.num_proximity = a.proximity_verts.size(0);
  p.num_vertices = a.x.size(0);
  p.num_obstacle_vertices = a.obstacle_x.size(0);
#define DC_SET_FLAG(name, bit, doc) p.name = (a.model_flags & (bit)) != 0;
  DC_MODEL_FLAGS(DC_SET_FLAG)
#undef DC_SET_FLAG
  return p;
}

}  // namespace diffcloth
