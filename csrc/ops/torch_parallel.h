// The core's parallel loops (core/parallel.h) on torch's threads: as many chunks as
// torch.get_num_threads() allows (one: serial, in the calling thread), the calling thread
// running one and torch's inter-op pool (at::launch) the others.
//
// Not at::parallel_for: torch's OpenMP threads spin after each parallel loop before they sleep
// (libgomp's GOMP_SPINCOUNT), and the step's loops end just before its CHOLMOD factorization,
// whose OpenBLAS threads then lose a core to the spinning thread (on 2 cores the 2-thread
// factorization took 50 or 100 ms from step to step). The inter-op pool's threads wait on a
// condition variable and leave the cores free at once.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <exception>
#include <memory>
#include <mutex>

#include "core/parallel.h"

namespace diffcloth {

inline ParallelFor torch_parallel_for() {
  return [](int64_t n, int64_t grain, const std::function<void(int64_t, int64_t)>& fn) {
    if (n <= 0) return;
    const int64_t g = std::max<int64_t>(grain, 1);
    const int64_t chunks = std::min<int64_t>(at::get_num_threads(), (n + g - 1) / g);
    if (chunks <= 1) return fn(0, n);
    const int64_t size = (n + chunks - 1) / chunks;
    // Each chunk is taken by whichever thread comes first, the caller included, so that the
    // caller never waits for a chunk no thread has started (no deadlock when the pool is busy,
    // e.g. with a loop nested in another).
    struct Shared {
      std::atomic<int64_t> next{0};
      std::mutex mutex;
      std::condition_variable finished;
      int64_t done = 0;
      std::exception_ptr error;
    };
    auto shared = std::make_shared<Shared>();
    auto work = [shared, &fn, n, size, chunks] {
      for (int64_t c = shared->next.fetch_add(1); c < chunks; c = shared->next.fetch_add(1)) {
        std::exception_ptr error;
        try {
          fn(c * size, std::min(n, (c + 1) * size));
        } catch (...) {
          error = std::current_exception();
        }
        std::lock_guard<std::mutex> lock(shared->mutex);
        if (error && !shared->error) shared->error = error;
        if (++shared->done == chunks) shared->finished.notify_all();
      }
    };
    for (int64_t k = 1; k < chunks; ++k) at::launch(work);
    work();
    std::unique_lock<std::mutex> lock(shared->mutex);
    shared->finished.wait(lock, [&] { return shared->done == chunks; });
    if (shared->error) std::rethrow_exception(shared->error);
  };
}

}  // namespace diffcloth
