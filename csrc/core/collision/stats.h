// Per-QP timing records of the collision backward passes, for the ablation benchmark.
// Thread-safe; the torch op layer exposes it as diffcloth::collision_stats / _reset.
#pragma once

#include <vector>

namespace diffcloth::collision {

enum class BackwardKind : int { QR = 0, KKT = 1 };

struct BackwardRecord {
  BackwardKind kind;
  long size;       // KKT: n + m unknowns; QR: active rank r (columns of the factored matrix)
  long variables;  // n of the QP
  double seconds;  // wall time of the factorization and solves
};

void record_backward(const BackwardRecord& record);
// Reorders the last 2 count records from [QR_1 .. QR_count, KKT_1 .. KKT_count] into pairs
// [QR_1, KKT_1, QR_2, KKT_2, ...] (the comparison runs every dense KKT after all the QR
// backwards of a call, so that their timings do not disturb each other).
void pair_last_records(long count);
std::vector<BackwardRecord> backward_records();
void reset_backward_records();

// When on, every impact zone's backward runs both ways (QR, then, after every zone's QR, the
// dense KKT on the same QP; recorded as consecutive pairs); the QR result is used. For the ablation. The dense KKT of a zone
// with more than kCompareMaxSize unknowns (n + m; its matrix alone would take 8 (n + m)^2
// bytes, 288 MB at the limit) is not run: its record has seconds = NaN.
constexpr long kCompareMaxSize = 6000;
void set_compare_backwards(bool on);
bool compare_backwards();

}  // namespace diffcloth::collision
