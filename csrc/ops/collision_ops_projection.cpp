// Torch ops of the projection QP layer (namespace diffcloth; helpers in collision_ops.h).
//
//  project(x, mass, G, h, use_qr=True) -> (z, lam)
//      x (any shape, N = x.numel()), mass (N,) > 0 the diagonal of W, G (m, N), h (m,).
//      z = argmin 1/2 (z - x)^T W (z - x) s.t. G z + h >= 0, shaped like x; lam (m,) >= 0
//      with W (z - x) = G^T lam. use_qr picks the backward (QR or dense KKT) of its autograd
//      formula and does not change the result.
//  project_backward_qr(grad_z, mass, G, h, z, lam) -> (grad_x, grad_G, grad_h)
//  project_backward_kkt(grad_z, mass, G, h, z, lam) -> (grad_x, grad_G, grad_h)
//      The QR route (SPQR on W^-1/2 G_A^T) and the dense KKT baseline; same shapes as the inputs.
#include <torch/library.h>

#include <vector>

#include "core/collision/qr_backward.h"
#include "ops/collision_ops.h"

namespace diffcloth::ops {

using namespace diffcloth::collision;
using at::Tensor;

namespace {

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
                                   const Tensor& h, bool /*use_qr: the backward's*/) {
  check_projection_inputs(x, mass, G, h);
  QPResult res =
      solve_projection_qp(to_vector(x), to_vector(mass), dense_to_sparse(G), to_vector(h));
  TORCH_CHECK_VALUE(res.feasible, "project: the constraints G z + h >= 0 are infeasible (G ",
                    G.sizes(), ")");
  TORCH_CHECK(res.converged, "project: the active-set solver did not converge in ", res.iterations,
              " iterations (m = ", G.size(0), ")");
  return {to_tensor(res.z).reshape(x.sizes()), to_tensor(res.lambda)};
}

std::tuple<Tensor, Tensor, Tensor> project_backward(const Tensor& grad_z, const Tensor& mass,
                                                    const Tensor& G, const Tensor& h,
                                                    const Tensor& z, const Tensor& lam,
                                                    bool use_qr) {
  check_projection_inputs(z, mass, G, h);
  check_f64(grad_z, "grad_z");
  check_f64(lam, "lam");
  TORCH_CHECK_VALUE(grad_z.numel() == z.numel(), "grad_z: expected ", z.numel(), " entries, got ",
                    grad_z.numel());
  TORCH_CHECK_VALUE(lam.dim() == 1 && lam.size(0) == G.size(0), "lam: expected shape (", G.size(0),
                    ",), got ", lam.sizes());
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

}  // namespace

// The projection ops: schemas and CPU kernels (autograd in diffcloth/_collision_ops.py).
TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  m.def(
      "project(Tensor x, Tensor mass, Tensor G, Tensor h, bool use_qr=True) -> "
      "(Tensor z, Tensor lam)",
      cpu_kernel(&project));
  m.def(
      "project_backward_qr(Tensor grad_z, Tensor mass, Tensor G, Tensor h, Tensor z, "
      "Tensor lam) -> (Tensor grad_x, Tensor grad_G, Tensor grad_h)",
      cpu_kernel(&project_backward_qr));
  m.def(
      "project_backward_kkt(Tensor grad_z, Tensor mass, Tensor G, Tensor h, Tensor z, "
      "Tensor lam) -> (Tensor grad_x, Tensor grad_G, Tensor grad_h)",
      cpu_kernel(&project_backward_kkt));
}

}  // namespace diffcloth::ops
