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

std::vector<BackwardRecord> backward_records() {
  std::lock_guard<std::mutex> lock(records_mutex());
  return records();
}

void reset_backward_records() {
  std::lock_guard<std::mutex> lock(records_mutex());
  records().clear();
}

}  // namespace diffcloth::collision
