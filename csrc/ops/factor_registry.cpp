// The registry of the Cholesky factors kept from implicit_step for its backward, with a
// memory limit past which the backward refactors instead.
#include "ops/factor_registry.h"

#include <torch/library.h>
#include <torch/torch.h>

#include <map>
#include <mutex>
#include <string>
#include <vector>

#include "core/cholmod_openmp.h"

namespace diffcloth {
namespace {

std::mutex g_factor_mutex;
std::map<int64_t, std::shared_ptr<StepFactor>> g_factors;
int64_t g_factor_bytes = 0;
int64_t g_factor_limit = int64_t(4) << 30;
int64_t g_next_factor = 0;

}  // namespace

int64_t store_factor(std::shared_ptr<StepFactor> L) {
  std::lock_guard<std::mutex> lock(g_factor_mutex);
  const int64_t bytes = L->bytes();
  if (g_factor_bytes + bytes > g_factor_limit) return -1;  // the backward will refactor
  const int64_t id = g_next_factor++;
  g_factor_bytes += bytes;
  g_factors[id] = std::move(L);
  return id;
}

std::shared_ptr<StepFactor> find_factor(int64_t id) {
  std::lock_guard<std::mutex> lock(g_factor_mutex);
  auto it = g_factors.find(id);
  return it == g_factors.end() ? nullptr : it->second;
}

namespace {

void release_factor(const at::Tensor& id_tensor) {
  const int64_t id = id_tensor.item<int64_t>();
  std::lock_guard<std::mutex> lock(g_factor_mutex);
  auto it = g_factors.find(id);
  if (it == g_factors.end()) return;
  g_factor_bytes -= it->second->bytes();
  g_factors.erase(it);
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

std::string cholmod_openmp_regions() { return cholmod_openmp::regions(); }

bool set_cholmod_inline_regions(bool on) { return cholmod_openmp::set_inline(on); }

}  // namespace

TORCH_LIBRARY_IMPL(diffcloth, CompositeExplicitAutograd, m) {
  m.impl("release_factor", &release_factor);
  m.impl("factor_memory", &factor_memory);
  m.impl("set_factor_memory_limit", &set_factor_memory_limit);
  m.impl("cholmod_openmp_regions", &cholmod_openmp_regions);
  m.impl("set_cholmod_inline_regions", &set_cholmod_inline_regions);
}

}  // namespace diffcloth
