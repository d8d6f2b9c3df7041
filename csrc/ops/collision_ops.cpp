#include "ops/collision_ops.h"

#include <algorithm>

namespace diffcloth::ops {

using at::Tensor;

void check_f64(const Tensor& t, const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kDouble, name, ": expected dtype float64, got ",
                   t.scalar_type());
  TORCH_CHECK(t.device().is_cpu(), name, ": expected a CPU tensor, got device ", t.device());
}

bool all_finite(const Tensor& t) {
  if (t.numel() == 0) return true;
  if (t.scalar_type() != at::kDouble || !t.is_contiguous() || !t.device().is_cpu())
    return at::isfinite(t).all().item<bool>();
  const double* p = t.data_ptr<double>();
  bool finite = true;
  for (int64_t k = 0, n = t.numel(); k < n; ++k) finite &= std::isfinite(p[k]);
  return finite;
}

double min_value(const Tensor& t) {
  if (!t.is_contiguous() || !t.device().is_cpu()) return t.min().item<double>();
  const double* p = t.data_ptr<double>();
  double least = p[0];
  for (int64_t k = 1, n = t.numel(); k < n; ++k) least = std::min(least, p[k]);
  return least;
}

void check_finite(const Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(all_finite(t), name, ": expected finite values, got NaN or inf");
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

collision::Positions to_positions(const Tensor& t, const char* name) {
  check_f64(t, name);
  TORCH_CHECK_VALUE(t.dim() == 2 && t.size(1) == 3, name, ": expected shape (n, 3), got ",
                    t.sizes());
  check_finite(t, name);
  Tensor c = t.contiguous();
  return Eigen::Map<const collision::Positions>(c.data_ptr<double>(), c.size(0), 3);
}

Tensor positions_tensor(const collision::Positions& p) {
  Tensor t = at::empty({long(p.rows()), 3}, at::dtype(at::kDouble));
  std::copy(p.data(), p.data() + p.size(), t.data_ptr<double>());
  return t;
}

Eigen::VectorXd vertex_masses(const Tensor& mass, long n) {
  check_f64(mass, "mass");
  TORCH_CHECK_VALUE(mass.dim() == 1 && mass.size(0) == n, "mass: expected shape (", n, ",), got ",
                    mass.sizes());
  check_finite(mass, "mass");
  TORCH_CHECK_VALUE(n == 0 || min_value(mass) > 0, "mass: expected positive entries, got minimum ",
                    min_value(mass));
  return to_vector(mass);
}

std::vector<int64_t> to_aliases(const std::optional<Tensor>& aliases, long n, const char* op) {
  if (!aliases.has_value() || !aliases->defined()) return {};
  const Tensor& a = *aliases;
  TORCH_CHECK_TYPE(a.scalar_type() == at::kLong, op, ": aliases: expected dtype int64, got ",
                   a.scalar_type());
  TORCH_CHECK_VALUE(a.device().is_cpu(), op, ": aliases: expected a CPU tensor, got device ",
                    a.device());
  TORCH_CHECK_VALUE(a.dim() == 1 && (a.size(0) == n || a.size(0) == 0), op,
                    ": aliases: expected shape (", n, ",) (or (0,) for none), got ", a.sizes());
  const Tensor c = a.contiguous();
  std::vector<int64_t> out(c.data_ptr<int64_t>(), c.data_ptr<int64_t>() + c.numel());
  try {
    check_aliases(out, n);
  } catch (const std::invalid_argument& e) {
    TORCH_CHECK_VALUE(false, op, ": ", e.what());
  }
  return out;
}

}  // namespace diffcloth::ops
