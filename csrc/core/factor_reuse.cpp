#include "core/factor_reuse.h"

#include <algorithm>
#include <cmath>

namespace diffcloth {

namespace {
double dot(const std::vector<double>& a, const std::vector<double>& b) {
  double s = 0.0;
  for (size_t k = 0; k < a.size(); ++k) s += a[k] * b[k];
  return s;
}
}  // namespace

int reuse_cg(const BlockPattern& pattern, const double* blocks, const CholeskyFactor& factor,
             const double* b, double* x, double tol, int max_iterations) {
  const size_t nd = static_cast<size_t>(3 * pattern.num_vertices());
  std::vector<double> r(b, b + nd), z(nd), q(nd), Aq(nd), xs(nd, 0.0);
  std::fill(x, x + nd, 0.0);
  if (!(dot(r, r) > 0)) return 0;
  factor.solve(r.data(), z.data());
  q = z;
  double rz = dot(r, z);
  for (int it = 1; it <= max_iterations; ++it) {
    pattern.multiply(blocks, q.data(), Aq.data());
    const double qAq = dot(q, Aq);
    if (!(qAq > 0) || !(rz > 0)) return -1;
    const double alpha = rz / qAq;
    for (size_t k = 0; k < nd; ++k) xs[k] += alpha * q[k], r[k] -= alpha * Aq[k];
    factor.solve(r.data(), z.data());
    // z = P^-1 A e: the error e itself when P is A's own factor, within the spread of
    // P^-1 A's eigenvalues about 1 for a recent one
    if (std::sqrt(dot(z, z)) <= tol * std::sqrt(dot(xs, xs))) {
      std::copy(xs.begin(), xs.end(), x);
      return it;
    }
    const double rz_new = dot(r, z);
    const double beta = rz_new / rz;
    rz = rz_new;
    for (size_t k = 0; k < nd; ++k) q[k] = z[k] + beta * q[k];
  }
  return -1;
}

StepFactor::StepFactor(std::shared_ptr<CholeskyFactor> own) : factor_(std::move(own)) {}

StepFactor::StepFactor(std::shared_ptr<CholeskyFactor> preconditioner,
                       std::shared_ptr<CholmodSolver> solver,
                       std::shared_ptr<const BlockPattern> pattern, std::vector<double> blocks)
    : factor_(std::move(preconditioner)),
      solver_(std::move(solver)),
      pattern_(std::move(pattern)),
      blocks_(std::move(blocks)) {}

void StepFactor::solve(const double* b, double* x, SolveCounts* counts) const {
  if (exact()) {
    factor_->solve(b, x);
    return;
  }
  const int it =
      reuse_cg(*pattern_, blocks_.data(), *factor_, b, x, kReuseTolerance, kReuseMaxIterations);
  if (counts) ++counts->pcg_solves, counts->cg_iterations += it < 0 ? kReuseMaxIterations : it;
  if (it >= 0) return;
  // not converged: A's own factor (its positive definiteness was shown by the forward's)
  std::vector<double> values(pattern_->entry_source().size());
  pattern_->to_csc(blocks_.data(), values.data());
  solver_->factorize(values.data())->solve(b, x);
  if (counts) ++counts->fallbacks, ++counts->factorizations;
}

int64_t StepFactor::bytes() const {
  return factor_->bytes() + static_cast<int64_t>(blocks_.size() * sizeof(double));
}

std::shared_ptr<CholeskyFactor> RecentFactors::take(int64_t scene, uint64_t pattern_id) {
  std::lock_guard<std::mutex> lock(mutex_);
  const auto it = slots_.find(scene);
  if (it == slots_.end() || it->second.pattern_id != pattern_id || it->second.stale) return nullptr;
  return it->second.factor;
}

void RecentFactors::keep(int64_t scene, RecentFactor f) {
  std::lock_guard<std::mutex> lock(mutex_);
  slots_[scene] = std::move(f);
}

void RecentFactors::clear() {
  std::lock_guard<std::mutex> lock(mutex_);
  slots_.clear();
}

}  // namespace diffcloth
