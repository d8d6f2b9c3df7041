#include "core/collision/stats.h"

#include <atomic>
#include <mutex>

namespace diffcloth::collision {

namespace {
std::mutex& records_mutex() {
  static std::mutex mutex;
  return mutex;
}
std::vector<BackwardRecord>& records() {
  static std::vector<BackwardRecord> all;
  return all;
}
std::atomic<bool>& compare_flag() {
  static std::atomic<bool> flag{false};
  return flag;
}
}  // namespace

void set_compare_backwards(bool on) { compare_flag() = on; }
bool compare_backwards() { return compare_flag(); }

void record_backward(const BackwardRecord& record) {
  std::lock_guard<std::mutex> lock(records_mutex());
  records().push_back(record);
}

void pair_last_records(long count) {
  std::lock_guard<std::mutex> lock(records_mutex());
  std::vector<BackwardRecord>& all = records();
  if (count <= 0 || long(all.size()) < 2 * count) return;
  const auto begin = all.end() - 2 * count;
  std::vector<BackwardRecord> tail(begin, all.end());
  for (long i = 0; i < count; ++i) {
    begin[2 * i] = tail[size_t(i)];
    begin[2 * i + 1] = tail[size_t(count + i)];
  }
}

std::vector<BackwardRecord> backward_records() {
  std::lock_guard<std::mutex> lock(records_mutex());
  return records();
}

void reset_backward_records() {
  std::lock_guard<std::mutex> lock(records_mutex());
  records().clear();
}

}  // namespace diffcloth::collision
