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
//  collision_stats() -> Tensor (R, 4): one row per backward QP solved since the last reset,
//      [kind (0 QR, 1 KKT), size (QR: active rank, KKT: n + m), n, seconds].
//  collision_stats_reset() -> ()
//  (CCD and collide ops are documented where they are defined below.)
#include <torch/library.h>
#include <torch/torch.h>

#include <cmath>
#include <stdexcept>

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

}  // namespace

}  // namespace diffcloth::ops

TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  m.def("project(Tensor x, Tensor mass, Tensor G, Tensor h) -> (Tensor z, Tensor lam)");
  m.def("project_backward_qr(Tensor grad_z, Tensor mass, Tensor G, Tensor h, Tensor z, "
        "Tensor lam) -> (Tensor grad_x, Tensor grad_G, Tensor grad_h)");
  m.def("project_backward_kkt(Tensor grad_z, Tensor mass, Tensor G, Tensor h, Tensor z, "
        "Tensor lam) -> (Tensor grad_x, Tensor grad_G, Tensor grad_h)");
  m.def("collision_stats() -> Tensor", &diffcloth::ops::collision_stats);
  m.def("collision_stats_reset() -> ()", &diffcloth::ops::collision_stats_reset);
}

TORCH_LIBRARY_IMPL(diffcloth, CPU, m) {
  m.impl("project", &diffcloth::ops::project);
  m.impl("project_backward_qr", &diffcloth::ops::project_backward_qr);
  m.impl("project_backward_kkt", &diffcloth::ops::project_backward_kkt);
}
