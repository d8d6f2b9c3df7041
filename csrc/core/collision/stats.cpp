#include "core/collision/stats.h"

#include <algorithm>
#include <atomic>
#include <mutex>

namespace diffcloth::collision {

namespace {

// A ring buffer of records: `buf` grows to `capacity`, then `head` marks the oldest record.
struct RecordRing {
  std::vector<BackwardRecord> buf;
  size_t head = 0;
  size_t capacity = kDefaultRecordCapacity;
  uint64_t dropped = 0;

  BackwardRecord& at(size_t i) { return buf[(head + i) % buf.size()]; }
  void push(const BackwardRecord& r) {
    if (buf.size() < capacity) {
      buf.push_back(r);
      return;
    }
    buf[head] = r;
    head = (head + 1) % capacity;
    ++dropped;
  }
  std::vector<BackwardRecord> ordered() {
    std::vector<BackwardRecord> out;
    out.reserve(buf.size());
    for (size_t i = 0; i < buf.size(); ++i) out.push_back(at(i));
    return out;
  }
};

std::mutex& records_mutex() {
  static std::mutex mutex;
  return mutex;
}
RecordRing& ring() {
  static RecordRing r;
  return r;
}
std::atomic<bool>& recording_flag() {
  static std::atomic<bool> flag{false};
  return flag;
}
std::atomic<bool>& compare_flag() {
  static std::atomic<bool> flag{false};
  return flag;
}

}  // namespace

void set_recording(bool on) { recording_flag() = on; }
bool recording() { return recording_flag().load(std::memory_order_relaxed); }

void set_compare_backwards(bool on) { compare_flag() = on; }
bool compare_backwards() { return compare_flag(); }

void set_record_capacity(size_t capacity) {
  capacity = std::max<size_t>(capacity, 1);
  std::lock_guard<std::mutex> lock(records_mutex());
  RecordRing& r = ring();
  std::vector<BackwardRecord> all = r.ordered();
  const size_t keep = std::min(all.size(), capacity);
  r.dropped += all.size() - keep;
  r.buf.assign(all.end() - long(keep), all.end());
  r.head = 0;
  r.capacity = capacity;
}

RecordSummary record_summary() {
  std::lock_guard<std::mutex> lock(records_mutex());
  const RecordRing& r = ring();
  return {recording(), r.capacity, r.buf.size(), r.dropped};
}

void record_backward(const BackwardRecord& record) {
  if (!recording()) return;
  std::lock_guard<std::mutex> lock(records_mutex());
  ring().push(record);
}

void pair_last_records(long count) {
  std::lock_guard<std::mutex> lock(records_mutex());
  RecordRing& r = ring();
  if (count <= 0 || r.buf.size() < size_t(2 * count)) return;
  const size_t begin = r.buf.size() - size_t(2 * count);
  std::vector<BackwardRecord> tail;
  tail.reserve(size_t(2 * count));
  for (size_t i = begin; i < r.buf.size(); ++i) tail.push_back(r.at(i));
  for (long i = 0; i < count; ++i) {
    r.at(begin + size_t(2 * i)) = tail[size_t(i)];
    r.at(begin + size_t(2 * i + 1)) = tail[size_t(count + i)];
  }
}

std::vector<BackwardRecord> backward_records() {
  std::lock_guard<std::mutex> lock(records_mutex());
  return ring().ordered();
}

void reset_backward_records() {
  std::lock_guard<std::mutex> lock(records_mutex());
  RecordRing& r = ring();
  r.buf.clear();
  r.buf.shrink_to_fit();
  r.head = 0;
  r.dropped = 0;
}

}  // namespace diffcloth::collision
