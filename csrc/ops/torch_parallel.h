// The core's parallel loops (core/parallel.h) on torch's intra-op threads: at::parallel_for,
// so that torch.set_num_threads applies (one thread: serial, in the calling thread).
#pragma once

#include <ATen/Parallel.h>

#include "core/parallel.h"

namespace diffcloth {

inline ParallelFor torch_parallel_for() {
  return [](int64_t n, int64_t grain, const std::function<void(int64_t, int64_t)>& fn) {
    at::parallel_for(0, n, grain, fn);
  };
}

}  // namespace diffcloth
