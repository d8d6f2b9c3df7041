#include "core/collision/stats.h"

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
}  // namespace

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
