// Torch ops of the collision layer (namespace diffcloth). All tensors are CPU float64 unless
// stated, indices int64; positions are (n, 3) row-major.
//
//  project(x, mass, G, h) -> (z, lam)
//      x (any shape, N = x.numel()), mass (N,) > 0 the diagonal of W, G (m, N), h (m,).
//      z = argmin 1/2 (z - x)^T W (z - x) s.t. G z + h >= 0, shaped like x; lam (m,) >= 0
//      with W (z - x) = G^T lam.
//  project_backward_qr(grad_z, mass, G, h, z, lam) -> (grad_x, grad_G, grad_h)
//  project_backward_kkt(grad_z, mass, G, h, z, lam) -> (grad_x, grad_G, grad_h)
//      The QR route (SPQR on W^-1/2 G_A^T) and the dense KKT baseline; same shapes as the inputs.
//  collide(x_start, x_end, faces, edges, mass, obs_start, obs_end, obs_faces, obs_edges,
//          self_collision, thickness, max_iterations, arcsim_rules=0) -> (z, kind, verts, t,
//          normal, weights, bary, flags, impact_x_end, iteration, lam, in_qp, frozen, status)
//      Cloth x_start, x_end (n, 3), faces (F, 3), edges (E, 2), mass (n,) per vertex (kg);
//      obstacle obs_start, obs_end (no, 3), obs_faces, obs_edges (may be empty). Runs
//      detection -> impact zones -> QPs until no impact remains (or the rigid fallback).
//      z (n, 3). Per impact (I): kind int64 (0 VF, 1 EE); verts (I, 4) int64 global (cloth
//      < n <= obstacle n + j); t, normal (I, 3), weights (I, 4), bary (I, 2), flags as for ccd;
//      impact_x_end (I, 4, 3) end positions of the motion it was found on; iteration (I,)
//      int64 (-1: found during the fallback); lam (I,); in_qp (I,) bool; frozen (n,) bool
//      (vertices kept at x_start by the fallback); status (6,) int64 = (iterations, impacts,
//      zones, converged, fallback, fallback_zones); timing (2,) float64 seconds = (detection,
//      response). arcsim_rules: bit 0, a round keeps only the impacts that share no cloth
//      vertex with an earlier one (by time of impact); bit 1, ArcSim's narrow phase
//      (continuous_collision_arcsim: only pairs that meet). Not differentiable by itself.
//  impact_projection(x, mass, verts, normal, weights, h, active=None) -> (z, lam)
//      x (n, 3), mass (n,), verts (I, 4) int64 cloth indices or -1 (fixed vertex, folded into h),
//      normal (I, 3), weights (I, 4), h (I,): per zone of impacts sharing vertices,
//      min 1/2 |z - x|_W^2 s.t. sum_k w_k n . z_k + h >= 0. z (n, 3), lam (I,). Optional
//      active (I,) bool: impacts expected to be active (e.g. lam > 0 from collide), where the
//      QPs start; the solution does not depend on it.
//  impact_projection_backward(grad_z, mass, verts, normal, weights, h, z, lam, use_qr)
//      -> (grad_x (n, 3), grad_normal (I, 3), grad_weights (I, 4), grad_h (I,)).
//  collision_stats() -> Tensor (R, 4): one row per backward QP solved since the last reset,
//      [kind (0 QR, 1 KKT), size (QR: active rank, KKT: n + m), n, seconds].
//  collision_stats_reset() -> ()
//  collision_compare_backwards(on) -> (): when on, each zone's QR backward is followed by the
//      dense KKT backward of the same QP (timed and recorded right after it, result unused).
//  ccd(x_start, x_end, kind, thickness) -> (hit, t, normal, weights, bary, flags)
//      x_start, x_end (B, 4, 3): pairs (p, a, b, c) for kind 0 (vertex-face) or (p0, p1, q0, q1)
//      for kind 1 (edge-edge). hit (B,) bool; t (B,) time of impact in [0, 1] (inf on a miss);
//      normal (B, 3); weights (B, 4); bary (B, 2) (VF: barycentrics of b, c; EE: edge params);
//      flags (B,) int64, bit 0 generic normal, bit 1 interior contact. Not differentiable.
//  time_of_impact(x_start, x_end, t) -> t: returns t (B,); its autograd formula is the implicit
//      derivative of the coplanarity cubic, computed by
//  time_of_impact_backward(grad_t, x_start, x_end, t) -> (grad_x_start, grad_x_end) (B, 4, 3).
#include <torch/library.h>
#include <torch/torch.h>

#include <ATen/Parallel.h>

#include <cmath>
#include <limits>
#include <optional>
#include <stdexcept>

#include "core/collision/ccd.h"
#include "core/collision/impact_zones.h"
#include "core/collision/qp.h"
#include "core/collision/qr_backward.h"
#include "core/collision/stats.h"

namespace diffcloth::ops {

using namespace diffcloth::collision;
using at::Tensor;

namespace {

void check_f64(const Tensor& t, const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kDouble, name, ": expected dtype float64, got ",
                   t.scalar_type());
  TORCH_CHECK(t.device().is_cpu(), name, ": expected a CPU tensor, got device ", t.device());
}

void check_finite(const Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(t.numel() == 0 || at::isfinite(t).all().item<bool>(), name,
                    ": expected finite values, got NaN or inf");
}

Eigen::VectorXd to_vector(const Tensor& t) {
  Tensor c = t.contiguous().reshape({-1});
  return Eigen::Map<const Eigen::VectorXd>(c.data_ptr<double>(), c.numel());
}

Tensor to_tensor(const Eigen::VectorXd& v) {
  Tensor t = at::empty({long(v.size())}, at::dtype(at::kDouble));
  std::copy(v.data(), v.data() + v.size(), t.data_ptr<double>());
  return t;
}

SparseRowMatrix dense_to_sparse(const Tensor& G) {
  Tensor c = G.contiguous();
  const long m = c.size(0), n = c.size(1);
  const double* g = c.data_ptr<double>();
  SparseRowMatrix S(m, n);
  std::vector<Eigen::Triplet<double, long>> trip;
  for (long i = 0; i < m; ++i)
    for (long j = 0; j < n; ++j)
      if (g[i * n + j] != 0) trip.emplace_back(i, j, g[i * n + j]);
  S.setFromTriplets(trip.begin(), trip.end());
  return S;
}

void check_projection_inputs(const Tensor& x, const Tensor& mass, const Tensor& G,
                             const Tensor& h) {
  check_f64(x, "x");
  check_f64(mass, "mass");
  check_f64(G, "G");
  check_f64(h, "h");
  const long N = x.numel();
  TORCH_CHECK_VALUE(mass.dim() == 1 && mass.numel() == N, "mass: expected shape (", N,
                    ",) matching x.numel(), got ", mass.sizes());
  TORCH_CHECK_VALUE(G.dim() == 2 && G.size(1) == N, "G: expected shape (m, ", N, "), got ",
                    G.sizes());
  TORCH_CHECK_VALUE(h.dim() == 1 && h.size(0) == G.size(0), "h: expected shape (", G.size(0),
                    ",), got ", h.sizes());
  check_finite(x, "x");
  check_finite(mass, "mass");
  check_finite(G, "G");
  check_finite(h, "h");
  TORCH_CHECK_VALUE(N == 0 || mass.min().item<double>() > 0,
                    "mass: expected positive entries, got minimum ", mass.min().item<double>());
}

std::tuple<Tensor, Tensor> project(const Tensor& x, const Tensor& mass, const Tensor& G,
                                   const Tensor& h) {
  check_projection_inputs(x, mass, G, h);
  QPResult res = solve_projection_qp(to_vector(x), to_vector(mass), dense_to_sparse(G),
                                     to_vector(h));
  TORCH_CHECK_VALUE(res.feasible, "project: the constraints G z + h >= 0 are infeasible (G ",
                    G.sizes(), ")");
  TORCH_CHECK(res.converged, "project: the active-set solver did not converge in ",
              res.iterations, " iterations (m = ", G.size(0), ")");
  return {to_tensor(res.z).reshape(x.sizes()), to_tensor(res.lambda)};
}

std::tuple<Tensor, Tensor, Tensor> project_backward(const Tensor& grad_z, const Tensor& mass,
                                                    const Tensor& G, const Tensor& h,
                                                    const Tensor& z, const Tensor& lam,
                                                    bool use_qr) {
  check_projection_inputs(z, mass, G, h);
  check_f64(grad_z, "grad_z");
  check_f64(lam, "lam");
  TORCH_CHECK_VALUE(grad_z.numel() == z.numel(), "grad_z: expected ", z.numel(),
                    " entries, got ", grad_z.numel());
  TORCH_CHECK_VALUE(lam.dim() == 1 && lam.size(0) == G.size(0), "lam: expected shape (",
                    G.size(0), ",), got ", lam.sizes());
  const SparseRowMatrix Gs = dense_to_sparse(G);
  const Eigen::VectorXd mv = to_vector(mass), zv = to_vector(z), lv = to_vector(lam);
  ProjectionAdjoint adj = use_qr ? qr_backward(mv, Gs, lv, to_vector(grad_z))
                                 : kkt_backward(mv, Gs, to_vector(h), zv, lv, to_vector(grad_z));
  Tensor grad_x = to_tensor(adj.d_z.cwiseProduct(mv)).reshape(z.sizes());
  // dL/dG = -mu z^T + lambda_eff d_z^T
  Tensor mu = to_tensor(adj.mu), le = to_tensor(adj.lambda_eff), dz = to_tensor(adj.d_z);
  Tensor zf = z.contiguous().reshape({-1});
  Tensor grad_G = at::outer(le, dz) - at::outer(mu, zf);
  return {grad_x, grad_G, -mu};
}

std::tuple<Tensor, Tensor, Tensor> project_backward_qr(const Tensor& grad_z, const Tensor& mass,
                                                       const Tensor& G, const Tensor& h,
                                                       const Tensor& z, const Tensor& lam) {
  return project_backward(grad_z, mass, G, h, z, lam, true);
}

std::tuple<Tensor, Tensor, Tensor> project_backward_kkt(const Tensor& grad_z, const Tensor& mass,
                                                        const Tensor& G, const Tensor& h,
                                                        const Tensor& z, const Tensor& lam) {
  return project_backward(grad_z, mass, G, h, z, lam, false);
}


void check_pairs(const Tensor& xs, const Tensor& xe) {
  check_f64(xs, "x_start");
  check_f64(xe, "x_end");
  TORCH_CHECK_VALUE(xs.dim() == 3 && xs.size(1) == 4 && xs.size(2) == 3,
                    "x_start: expected shape (B, 4, 3), got ", xs.sizes());
  TORCH_CHECK_VALUE(xe.sizes() == xs.sizes(), "x_end: expected shape ", xs.sizes(), ", got ",
                    xe.sizes());
  check_finite(xs, "x_start");
  check_finite(xe, "x_end");
}

std::array<Vec3, 4> pair_points(const double* p) {
  std::array<Vec3, 4> out;
  for (int k = 0; k < 4; ++k) out[k] = Vec3(p[3 * k], p[3 * k + 1], p[3 * k + 2]);
  return out;
}

std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> ccd(const Tensor& x_start,
                                                               const Tensor& x_end, int64_t kind,
                                                               double thickness) {
  check_pairs(x_start, x_end);
  TORCH_CHECK_VALUE(kind == 0 || kind == 1, "kind: expected 0 (vertex-face) or 1 (edge-edge), got ",
                    kind);
  TORCH_CHECK_VALUE(thickness >= 0 && std::isfinite(thickness),
                    "thickness: expected a finite value >= 0, got ", thickness);
  const long B = x_start.size(0);
  Tensor xs = x_start.contiguous(), xe = x_end.contiguous();
  Tensor hit = at::zeros({B}, at::dtype(at::kBool));
  Tensor t = at::full({B}, std::numeric_limits<double>::infinity(), at::dtype(at::kDouble));
  Tensor normal = at::zeros({B, 3}, at::dtype(at::kDouble));
  Tensor weights = at::zeros({B, 4}, at::dtype(at::kDouble));
  Tensor bary = at::zeros({B, 2}, at::dtype(at::kDouble));
  Tensor flags = at::zeros({B}, at::dtype(at::kLong));
  const double *ps = xs.data_ptr<double>(), *pe = xe.data_ptr<double>();
  auto* ph = hit.data_ptr<bool>();
  double *pt = t.data_ptr<double>(), *pn = normal.data_ptr<double>();
  double *pw = weights.data_ptr<double>(), *pb = bary.data_ptr<double>();
  int64_t* pf = flags.data_ptr<int64_t>();
  at::parallel_for(0, B, 256, [&](int64_t lo, int64_t hi) {
    for (int64_t i = lo; i < hi; ++i) {
      const CCDResult r = continuous_collision(static_cast<PairKind>(kind),
                                               pair_points(ps + 12 * i),
                                               pair_points(pe + 12 * i), thickness);
      if (!r.hit) continue;
      ph[i] = true;
      pt[i] = r.t;
      for (int d = 0; d < 3; ++d) pn[3 * i + d] = r.normal[d];
      for (int k = 0; k < 4; ++k) pw[4 * i + k] = r.weights[k];
      pb[2 * i] = r.bary[0];
      pb[2 * i + 1] = r.bary[1];
      pf[i] = r.flags;
    }
  });
  return {hit, t, normal, weights, bary, flags};
}

Tensor time_of_impact(const Tensor& x_start, const Tensor& x_end, const Tensor& t) {
  check_pairs(x_start, x_end);
  check_f64(t, "t");
  TORCH_CHECK_VALUE(t.dim() == 1 && t.size(0) == x_start.size(0), "t: expected shape (",
                    x_start.size(0), ",), got ", t.sizes());
  return t.clone();
}

std::tuple<Tensor, Tensor> time_of_impact_backward(const Tensor& grad_t, const Tensor& x_start,
                                                   const Tensor& x_end, const Tensor& t) {
  check_pairs(x_start, x_end);
  check_f64(grad_t, "grad_t");
  check_f64(t, "t");
  const long B = x_start.size(0);
  TORCH_CHECK_VALUE(t.numel() == B && grad_t.numel() == B, "t, grad_t: expected (", B,
                    ",), got ", t.sizes(), " and ", grad_t.sizes());
  Tensor xs = x_start.contiguous(), xe = x_end.contiguous();
  Tensor tc = t.contiguous(), gc = grad_t.contiguous();
  Tensor gs = at::zeros_like(xs), ge = at::zeros_like(xe);
  const double *ps = xs.data_ptr<double>(), *pe = xe.data_ptr<double>();
  const double *pt = tc.data_ptr<double>(), *pg = gc.data_ptr<double>();
  double *pgs = gs.data_ptr<double>(), *pge = ge.data_ptr<double>();
  at::parallel_for(0, B, 256, [&](int64_t lo, int64_t hi) {
    for (int64_t i = lo; i < hi; ++i) {
      if (!std::isfinite(pt[i]) || pg[i] == 0) continue;
      std::array<Vec3, 4> ds, de;
      time_of_impact_gradient(pair_points(ps + 12 * i), pair_points(pe + 12 * i), pt[i], ds, de);
      for (int k = 0; k < 4; ++k)
        for (int d = 0; d < 3; ++d) {
          pgs[12 * i + 3 * k + d] = pg[i] * ds[k][d];
          pge[12 * i + 3 * k + d] = pg[i] * de[k][d];
        }
    }
  });
  return {gs, ge};
}


Positions to_positions(const Tensor& t, const char* name) {
  check_f64(t, name);
  TORCH_CHECK_VALUE(t.dim() == 2 && t.size(1) == 3, name, ": expected shape (n, 3), got ",
                    t.sizes());
  check_finite(t, name);
  Tensor c = t.contiguous();
  return Eigen::Map<const Positions>(c.data_ptr<double>(), c.size(0), 3);
}

template <int K>
Eigen::Matrix<long, Eigen::Dynamic, K, Eigen::RowMajor> to_indices(const Tensor& t,
                                                                    const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kLong, name, ": expected dtype int64, got ",
                   t.scalar_type());
  TORCH_CHECK_VALUE(t.dim() == 2 && t.size(1) == K, name, ": expected shape (*, ", K, "), got ",
                    t.sizes());
  Tensor c = t.contiguous();
  return Eigen::Map<const Eigen::Matrix<long, Eigen::Dynamic, K, Eigen::RowMajor>>(
      reinterpret_cast<const long*>(c.data_ptr<int64_t>()), c.size(0), K);
}

Tensor positions_tensor(const Positions& p) {
  Tensor t = at::empty({long(p.rows()), 3}, at::dtype(at::kDouble));
  std::copy(p.data(), p.data() + p.size(), t.data_ptr<double>());
  return t;
}

std::vector<ZoneConstraint> zone_constraints(const Tensor& verts, const Tensor& normal,
                                             const Tensor& weights, const Tensor& h, long n) {
  const auto V = to_indices<4>(verts, "verts");
  const long I = V.rows();
  check_f64(normal, "normal");
  check_f64(weights, "weights");
  check_f64(h, "h");
  TORCH_CHECK_VALUE(normal.dim() == 2 && normal.size(0) == I && normal.size(1) == 3,
                    "normal: expected shape (", I, ", 3), got ", normal.sizes());
  TORCH_CHECK_VALUE(weights.dim() == 2 && weights.size(0) == I && weights.size(1) == 4,
                    "weights: expected shape (", I, ", 4), got ", weights.sizes());
  TORCH_CHECK_VALUE(h.dim() == 1 && h.size(0) == I, "h: expected shape (", I, ",), got ",
                    h.sizes());
  check_finite(normal, "normal");
  check_finite(weights, "weights");
  check_finite(h, "h");
  Tensor nc = normal.contiguous(), wc = weights.contiguous(), hc = h.contiguous();
  const double* pn = nc.data_ptr<double>();
  const double* pw = wc.data_ptr<double>();
  const double* ph = hc.data_ptr<double>();
  std::vector<ZoneConstraint> cons(I);
  for (long i = 0; i < I; ++i) {
    bool any = false;
    for (int k = 0; k < 4; ++k) {
      TORCH_CHECK_VALUE(V(i, k) >= -1 && V(i, k) < n, "verts: expected indices in [-1, ", n,
                        "), got ", V(i, k), " at (", i, ", ", k, ")");
      cons[i].verts[k] = V(i, k);
      cons[i].weights[k] = pw[4 * i + k];
      any = any || V(i, k) >= 0;
    }
    TORCH_CHECK_VALUE(any, "verts: impact ", i, " has no cloth vertex");
    cons[i].normal = Vec3(pn[3 * i], pn[3 * i + 1], pn[3 * i + 2]);
    cons[i].h = ph[i];
  }
  return cons;
}

Eigen::VectorXd vertex_masses(const Tensor& mass, long n) {
  check_f64(mass, "mass");
  TORCH_CHECK_VALUE(mass.dim() == 1 && mass.size(0) == n, "mass: expected shape (", n,
                    ",), got ", mass.sizes());
  check_finite(mass, "mass");
  TORCH_CHECK_VALUE(n == 0 || mass.min().item<double>() > 0,
                    "mass: expected positive entries, got minimum ", mass.min().item<double>());
  return to_vector(mass);
}

std::tuple<Tensor, Tensor> impact_projection(const Tensor& x, const Tensor& mass,
                                             const Tensor& verts, const Tensor& normal,
                                             const Tensor& weights, const Tensor& h,
                                             const std::optional<Tensor>& active) {
  const Positions X = to_positions(x, "x");
  const Eigen::VectorXd M = vertex_masses(mass, X.rows());
  const auto cons = zone_constraints(verts, normal, weights, h, X.rows());
  std::vector<char> hint;
  if (active.has_value() && active->defined()) {
    TORCH_CHECK_VALUE(active->dim() == 1 && active->size(0) == long(cons.size()) &&
                          active->scalar_type() == at::kBool,
                      "active: expected a bool tensor of shape (", cons.size(), ",), got ",
                      active->scalar_type(), " ", active->sizes());
    const Tensor a = active->contiguous();
    const bool* p = a.data_ptr<bool>();
    hint.assign(p, p + cons.size());
  }
  const ZoneSolution sol = solve_impact_zones(X, M, cons, nullptr, hint);
  for (size_t zi = 0; zi < sol.failed.size(); ++zi)
    TORCH_CHECK_VALUE(!sol.failed[zi], "impact_projection: the QP of impact zone ", zi,
                      " is infeasible or did not converge");
  return {positions_tensor(sol.z), to_tensor(sol.lambda)};
}

std::tuple<Tensor, Tensor, Tensor, Tensor> impact_projection_backward(
    const Tensor& grad_z, const Tensor& mass, const Tensor& verts, const Tensor& normal,
    const Tensor& weights, const Tensor& h, const Tensor& z, const Tensor& lam, bool use_qr) {
  const Positions Z = to_positions(z, "z");
  const Positions GZ = to_positions(grad_z, "grad_z");
  TORCH_CHECK_VALUE(GZ.rows() == Z.rows(), "grad_z: expected ", Z.rows(), " rows, got ",
                    GZ.rows());
  const Eigen::VectorXd M = vertex_masses(mass, Z.rows());
  const auto cons = zone_constraints(verts, normal, weights, h, Z.rows());
  check_f64(lam, "lam");
  TORCH_CHECK_VALUE(lam.dim() == 1 && lam.size(0) == long(cons.size()), "lam: expected shape (",
                    cons.size(), ",), got ", lam.sizes());
  const ZoneGradients g = impact_zones_backward(M, cons, Z, to_vector(lam), GZ, use_qr);
  const long I = long(cons.size());
  Tensor gn = at::empty({I, 3}, at::dtype(at::kDouble));
  Tensor gw = at::empty({I, 4}, at::dtype(at::kDouble));
  std::copy(g.grad_normal.data(), g.grad_normal.data() + 3 * I, gn.data_ptr<double>());
  std::copy(g.grad_weights.data(), g.grad_weights.data() + 4 * I, gw.data_ptr<double>());
  return {positions_tensor(g.grad_x), gn, gw, to_tensor(g.grad_h)};
}

std::vector<Tensor> collide(const Tensor& x_start, const Tensor& x_end, const Tensor& faces,
                            const Tensor& edges, const Tensor& mass, const Tensor& obs_start,
                            const Tensor& obs_end, const Tensor& obs_faces,
                            const Tensor& obs_edges, bool self_collision, double thickness,
                            int64_t max_iterations, int64_t arcsim_rules) {
  SurfaceMesh cloth{to_positions(x_start, "x_start"), to_positions(x_end, "x_end"),
                    to_indices<3>(faces, "faces"), to_indices<2>(edges, "edges")};
  const long n = cloth.start.rows();
  TORCH_CHECK_VALUE(cloth.end.rows() == n, "x_end: expected shape (", n, ", 3), got ",
                    x_end.sizes());
  SurfaceMesh obstacle{to_positions(obs_start, "obs_start"), to_positions(obs_end, "obs_end"),
                       to_indices<3>(obs_faces, "obs_faces"),
                       to_indices<2>(obs_edges, "obs_edges")};
  TORCH_CHECK_VALUE(obstacle.end.rows() == obstacle.start.rows(), "obs_end: expected shape (",
                    obstacle.start.rows(), ", 3), got ", obs_end.sizes());
  const Eigen::VectorXd M = vertex_masses(mass, n);
  TORCH_CHECK_VALUE(thickness >= 0 && std::isfinite(thickness),
                    "thickness: expected a finite value >= 0, got ", thickness);
  TORCH_CHECK_VALUE(max_iterations >= 1, "max_iterations: expected >= 1, got ", max_iterations);
  CollisionOptions opt{self_collision, thickness, int(max_iterations), (arcsim_rules & 1) != 0,
                       (arcsim_rules & 2) != 0};
  CollisionResult res;
  try {
    res = resolve_collisions(cloth, M, obstacle, opt);
  } catch (const std::invalid_argument& e) {
    TORCH_CHECK_VALUE(false, "collide: ", e.what());
  }
  const long I = long(res.impacts.size());
  auto L = at::dtype(at::kLong);
  auto D = at::dtype(at::kDouble);
  Tensor kind = at::empty({I}, L), verts = at::empty({I, 4}, L), t = at::empty({I}, D);
  Tensor nrm = at::empty({I, 3}, D), w = at::empty({I, 4}, D), bary = at::empty({I, 2}, D);
  Tensor flags = at::empty({I}, L), xe = at::empty({I, 4, 3}, D), iter = at::empty({I}, L);
  Tensor in_qp = at::empty({I}, at::dtype(at::kBool));
  Tensor frozen = at::empty({n}, at::dtype(at::kBool));
  for (long i = 0; i < I; ++i) {
    const Impact& imp = res.impacts[i];
    kind[i] = int64_t(imp.kind);
    t[i] = imp.t;
    flags[i] = imp.flags;
    iter[i] = imp.iteration;
    in_qp[i] = bool(res.in_qp[i]);
    auto pv = verts.data_ptr<int64_t>() + 4 * i;
    auto pw = w.data_ptr<double>() + 4 * i;
    auto px = xe.data_ptr<double>() + 12 * i;
    for (int k = 0; k < 4; ++k) {
      pv[k] = imp.verts[k];
      pw[k] = imp.weights[k];
      for (int d = 0; d < 3; ++d) px[3 * k + d] = imp.x_end[k][d];
    }
    for (int d = 0; d < 3; ++d) nrm.data_ptr<double>()[3 * i + d] = imp.normal[d];
    bary.data_ptr<double>()[2 * i] = imp.bary[0];
    bary.data_ptr<double>()[2 * i + 1] = imp.bary[1];
  }
  for (long v = 0; v < n; ++v) frozen.data_ptr<bool>()[v] = bool(res.frozen[v]);
  const CollisionStatus& st = res.status;
  Tensor status = at::tensor(std::vector<int64_t>{st.iterations, st.impacts, st.zones,
                                                  st.converged, st.fallback, st.fallback_zones},
                             L);
  Tensor timing = at::tensor(std::vector<double>{st.detection_seconds, st.response_seconds}, D);
  return {positions_tensor(res.z), kind, verts, t, nrm, w, bary, flags, xe, iter,
          to_tensor(res.lambda), in_qp, frozen, status, timing};
}

Tensor collision_stats() {
  const auto rec = backward_records();
  Tensor t = at::empty({long(rec.size()), 4}, at::dtype(at::kDouble));
  auto a = t.accessor<double, 2>();
  for (size_t i = 0; i < rec.size(); ++i) {
    a[i][0] = double(int(rec[i].kind));
    a[i][1] = double(rec[i].size);
    a[i][2] = double(rec[i].variables);
    a[i][3] = rec[i].seconds;
  }
  return t;
}

void collision_stats_reset() { reset_backward_records(); }

void collision_compare_backwards(bool on) { set_compare_backwards(on); }

}  // namespace

}  // namespace diffcloth::ops

TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  m.def("project(Tensor x, Tensor mass, Tensor G, Tensor h) -> (Tensor z, Tensor lam)");
  m.def("project_backward_qr(Tensor grad_z, Tensor mass, Tensor G, Tensor h, Tensor z, "
        "Tensor lam) -> (Tensor grad_x, Tensor grad_G, Tensor grad_h)");
  m.def("project_backward_kkt(Tensor grad_z, Tensor mass, Tensor G, Tensor h, Tensor z, "
        "Tensor lam) -> (Tensor grad_x, Tensor grad_G, Tensor grad_h)");
  m.def("ccd(Tensor x_start, Tensor x_end, int kind, float thickness) -> (Tensor hit, Tensor t, "
        "Tensor normal, Tensor weights, Tensor bary, Tensor flags)");
  m.def("time_of_impact(Tensor x_start, Tensor x_end, Tensor t) -> Tensor");
  m.def("time_of_impact_backward(Tensor grad_t, Tensor x_start, Tensor x_end, Tensor t) -> "
        "(Tensor grad_x_start, Tensor grad_x_end)");
  m.def("collide(Tensor x_start, Tensor x_end, Tensor faces, Tensor edges, Tensor mass, "
        "Tensor obs_start, Tensor obs_end, Tensor obs_faces, Tensor obs_edges, "
        "bool self_collision, float thickness, int max_iterations, "
        "int arcsim_rules=0) -> Tensor[]");
  m.def("impact_projection(Tensor x, Tensor mass, Tensor verts, Tensor normal, Tensor weights, "
        "Tensor h, Tensor? active=None) -> (Tensor z, Tensor lam)");
  m.def("impact_projection_backward(Tensor grad_z, Tensor mass, Tensor verts, Tensor normal, "
        "Tensor weights, Tensor h, Tensor z, Tensor lam, bool use_qr) -> (Tensor grad_x, "
        "Tensor grad_normal, Tensor grad_weights, Tensor grad_h)");
  m.def("collision_stats() -> Tensor", &diffcloth::ops::collision_stats);
  m.def("collision_stats_reset() -> ()", &diffcloth::ops::collision_stats_reset);
  m.def("collision_compare_backwards(bool on) -> ()",
        &diffcloth::ops::collision_compare_backwards);
}

TORCH_LIBRARY_IMPL(diffcloth, CPU, m) {
  m.impl("project", &diffcloth::ops::project);
  m.impl("project_backward_qr", &diffcloth::ops::project_backward_qr);
  m.impl("project_backward_kkt", &diffcloth::ops::project_backward_kkt);
  m.impl("ccd", &diffcloth::ops::ccd);
  m.impl("collide", &diffcloth::ops::collide);
  m.impl("impact_projection", &diffcloth::ops::impact_projection);
  m.impl("impact_projection_backward", &diffcloth::ops::impact_projection_backward);
  m.impl("time_of_impact", &diffcloth::ops::time_of_impact);
  m.impl("time_of_impact_backward", &diffcloth::ops::time_of_impact_backward);
}
