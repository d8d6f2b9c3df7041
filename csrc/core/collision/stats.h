// Per-QP timing records of the collision backward passes, for the ablation benchmark.
//
// Recording is off by default: record_backward then does nothing, and the backward passes do
// not time themselves. When on, records go to a ring buffer of `capacity` records (oldest
// first); once it is full each new record replaces the oldest one and the dropped count grows,
// so memory stays bounded however long recording is left on. Thread-safe; the torch op layer
// exposes it as diffcloth::collision_stats* (csrc/ops/collision_ops_stats.cpp).
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

namespace diffcloth::collision {

enum class BackwardKind : int { QR = 0, KKT = 1 };

struct BackwardRecord {
  BackwardKind kind;
  long size;       // KKT: n + m unknowns; QR: active rank r (columns of the factored matrix)
  long variables;  // n of the QP
  double seconds;  // wall time of the factorization and solves
};

// 2^20 records (32 MiB at most).
constexpr size_t kDefaultRecordCapacity = size_t(1) << 20;

void set_recording(bool on);
bool recording();
// Keeps the newest min(records, capacity) records (the others count as dropped). capacity >= 1.
void set_record_capacity(size_t capacity);

struct RecordSummary {
  bool recording = false;
  size_t capacity = 0;
  size_t records = 0;    // held now
  uint64_t dropped = 0;  // overwritten or cut since the last reset
};
RecordSummary record_summary();

// Appends a record while recording is on; otherwise does nothing.
void record_backward(const BackwardRecord& record);
// Reorders the last 2 count records from [QR_1 .. QR_count, KKT_1 .. KKT_count] into pairs
// [QR_1, KKT_1, QR_2, KKT_2, ...] (the comparison runs every dense KKT after all the QR
// backwards of a call, so that their timings do not disturb each other). Leaves the records
// as they are when fewer than 2 count are held.
void pair_last_records(long count);
// The records held, oldest first.
std::vector<BackwardRecord> backward_records();
// Clears the records and the dropped count (recording and capacity are kept).
void reset_backward_records();

// When on (and recording is on), every impact zone's backward runs both ways (QR, then, after
// every zone's QR, the dense KKT on the same QP; recorded as consecutive pairs); the QR result
// is used. For the ablation. The dense KKT of a zone with more than kCompareMaxSize unknowns
// (n + m; its matrix alone would take 8 (n + m)^2 bytes, 288 MB at the limit) is not run: its
// record has seconds = NaN.
constexpr long kCompareMaxSize = 6000;
void set_compare_backwards(bool on);
bool compare_backwards();

}  // namespace diffcloth::collision
