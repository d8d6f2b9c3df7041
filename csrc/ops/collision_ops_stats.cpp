// Torch ops of the per-QP backward records (namespace diffcloth; core/collision/stats.h).
// Recording is off until collision_stats_configure turns it on.
//
//  collision_stats() -> Tensor (R, 4): the records held, oldest first, one row per backward
//      QP solved while recording was on: [kind (0 QR, 1 KKT), size (QR: active rank, KKT:
//      n + m), n, seconds].
//  collision_stats_reset() -> (): clears the records and the dropped count.
//  collision_stats_configure(on, capacity=-1) -> (): recording on or off; capacity >= 1 sets
//      the most records held (the newest are kept), -1 keeps it.
//  collision_stats_info() -> int[] (recording, capacity, records held, records dropped).
//  collision_compare_backwards(on) -> (): when on (and recording), each zone's QR backward is
//      followed by the dense KKT backward of the same QP (timed and recorded right after it,
//      result unused).
#include <torch/library.h>
#include <torch/torch.h>

#include <vector>

#include "core/collision/stats.h"

namespace diffcloth::ops {

using namespace diffcloth::collision;
using at::Tensor;

namespace {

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

void collision_stats_configure(bool on, int64_t capacity) {
  TORCH_CHECK_VALUE(capacity == -1 || capacity >= 1,
                    "capacity: expected a positive number of records (or -1 to keep it), got ",
                    capacity);
  if (capacity >= 1) set_record_capacity(size_t(capacity));
  set_recording(on);
}

std::vector<int64_t> collision_stats_info() {
  const RecordSummary s = record_summary();
  return {int64_t(s.recording), int64_t(s.capacity), int64_t(s.records), int64_t(s.dropped)};
}

void collision_compare_backwards(bool on) { set_compare_backwards(on); }

}  // namespace

// Catch-all kernels: these ops take no tensor.
TORCH_LIBRARY_FRAGMENT(diffcloth, m) {
  m.def("collision_stats() -> Tensor", &collision_stats);
  m.def("collision_stats_reset() -> ()", &collision_stats_reset);
  m.def("collision_stats_configure(bool on, int capacity=-1) -> ()", &collision_stats_configure);
  m.def("collision_stats_info() -> int[]", &collision_stats_info);
  m.def("collision_compare_backwards(bool on) -> ()", &collision_compare_backwards);
}

}  // namespace diffcloth::ops
