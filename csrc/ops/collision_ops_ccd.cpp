// Torch ops of continuous collision detection (namespace diffcloth; helpers in
// collision_ops.h).
//
//  ccd(x_start, x_end, kind, thickness) -> (hit, t, normal, weights, bary, flags)
//      x_start, x_end (B, 4, 3): pairs (p, a, b, c) for kind 0 (vertex-face) or (p0, p1, q0, q1)
//      for kind 1 (edge-edge). hit (B,) bool; t (B,) time of impact in [0, 1] (inf on a miss);
//      normal (B, 3); weights (B, 4); bary (B, 2) (VF: barycentrics of b, c; EE: edge params);
//      flags (B,) int64, bit 0 generic normal, bit 1 interior contact. Not differentiable.
//  time_of_impact(x_start, x_end, t) -> t: returns t (B,); its autograd formula is the implicit
//      derivative of the coplanarity cubic, computed by
//  time_of_impact_backward(grad_t, x_start, x_end, t) -> (grad_x_start, grad_x_end) (B, 4, 3).
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <array>
#include <cmath>
#include <limits>

#include "core/collision/ccd.h"
#include "ops/collision_ops.h"

namespace diffcloth::ops {

using namespace diffcloth::collision;
using at::Tensor;

namespace {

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
      const CCDResult r =
          continuous_collision(static_cast<PairKind>(kind), pair_points(ps + 12 * i),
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
  TORCH_CHECK_VALUE(t.numel() == B && grad_t.numel() == B, "t, grad_t: expected (", B, ",), got ",
                    t.sizes(), " and ", grad_t.sizes());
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

}  // namespace

// The detection ops; only time_of_impact has an autograd formula.
TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  m.def(
      "ccd(Tensor x_start, Tensor x_end, int kind, float thickness) -> (Tensor hit, Tensor t, "
      "Tensor normal, Tensor weights, Tensor bary, Tensor flags)",
      cpu_kernel(&ccd));
  m.def("time_of_impact(Tensor x_start, Tensor x_end, Tensor t) -> Tensor",
        cpu_kernel(&time_of_impact));
  m.def(
      "time_of_impact_backward(Tensor grad_t, Tensor x_start, Tensor x_end, Tensor t) -> "
      "(Tensor grad_x_start, Tensor grad_x_end)",
      cpu_kernel(&time_of_impact_backward));
}

}  // namespace diffcloth::ops
