// Parallel loops for the torch-free core. The caller supplies the runner (the ops pass
// ops/torch_parallel.h's: the calling thread and torch's inter-op pool, as many chunks as
// torch.get_num_threads() allows); the default runs serially. Work is split into chunks or tasks
// that do not depend on the thread count, and results are combined in a fixed order, so that they
// are the same for any thread count.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <functional>

namespace diffcloth {

// Runs fn(begin, end) over disjoint chunks that cover [0, n), possibly in parallel; a chunk
// holds at least `grain` items where n allows.
using ParallelFor =
    std::function<void(int64_t n, int64_t grain, const std::function<void(int64_t, int64_t)>& fn)>;

// The ParallelFor that runs everything in the calling thread.
inline void serial_loop(int64_t n, int64_t, const std::function<void(int64_t, int64_t)>& fn) {
  if (n > 0) fn(0, n);
}

// Runs task(i) once for every i in [0, count): each worker takes the next task in index
// order when it is free (tasks of unequal cost balance; put the costly ones first). A task
// must not depend on which worker runs it or on the other tasks' progress.
inline void run_tasks(const ParallelFor& pfor, int64_t count,
                      const std::function<void(int64_t)>& task) {
  if (count <= 0) return;
  if (count == 1) return task(0);
  std::atomic<int64_t> next{0};
  constexpr int64_t kMaxWorkers = 1024;
  pfor(std::min(count, kMaxWorkers), 1, [&](int64_t, int64_t) {
    for (int64_t i = next.fetch_add(1); i < count; i = next.fetch_add(1)) task(i);
  });
}

}  // namespace diffcloth
