// The per-QP backward records (core/collision/stats.h): off by default, a ring buffer of
// bounded capacity with a dropped count, comparison pairs.
#include <gtest/gtest.h>

#include <vector>

#include "core/collision/stats.h"

namespace diffcloth::collision {
namespace {

// Each test starts and ends with the defaults: off, default capacity, no records.
class Records : public ::testing::Test {
 protected:
  void SetUp() override { restore(); }
  void TearDown() override { restore(); }
  static void restore() {
    set_recording(false);
    set_record_capacity(kDefaultRecordCapacity);
    reset_backward_records();
  }
  static BackwardRecord qr(long n) { return {BackwardKind::QR, 1, n, 0.5}; }
  static std::vector<long> variables() {
    std::vector<long> out;
    for (const BackwardRecord& r : backward_records()) out.push_back(r.variables);
    return out;
  }
};

TEST_F(Records, NothingIsKeptWhileRecordingIsOff) {
  EXPECT_FALSE(recording());
  record_backward(qr(1));
  EXPECT_TRUE(backward_records().empty());
  set_recording(true);
  record_backward(qr(2));
  EXPECT_EQ(variables(), (std::vector<long>{2}));
  const RecordSummary s = record_summary();
  EXPECT_TRUE(s.recording);
  EXPECT_EQ(s.capacity, kDefaultRecordCapacity);
  EXPECT_EQ(s.records, 1u);
  EXPECT_EQ(s.dropped, 0u);
}

TEST_F(Records, RingBufferKeepsTheNewestAndCountsTheDropped) {
  set_recording(true);
  set_record_capacity(3);
  for (long n = 1; n <= 7; ++n) record_backward(qr(n));
  EXPECT_EQ(variables(), (std::vector<long>{5, 6, 7}));
  EXPECT_EQ(record_summary().dropped, 4u);
  set_record_capacity(2);  // a smaller capacity keeps the newest
  EXPECT_EQ(variables(), (std::vector<long>{6, 7}));
  EXPECT_EQ(record_summary().dropped, 5u);
  set_record_capacity(4);
  record_backward(qr(8));
  EXPECT_EQ(variables(), (std::vector<long>{6, 7, 8}));
  reset_backward_records();
  EXPECT_EQ(record_summary().records, 0u);
  EXPECT_EQ(record_summary().dropped, 0u);
  EXPECT_TRUE(recording());  // a reset keeps the switch and the capacity
  EXPECT_EQ(record_summary().capacity, 4u);
}

TEST_F(Records, LastRecordsArePairedAcrossTheRingsWrap) {
  set_recording(true);
  set_record_capacity(5);
  record_backward(qr(0));
  record_backward(qr(0));  // the ring wraps while the four below come in
  for (long n : {1, 2}) record_backward({BackwardKind::QR, 1, n, 0.1});
  for (long n : {1, 2}) record_backward({BackwardKind::KKT, 1, n, 0.2});
  pair_last_records(2);
  const auto rec = backward_records();
  ASSERT_EQ(rec.size(), 5u);
  const BackwardKind Q = BackwardKind::QR, K = BackwardKind::KKT;
  const std::vector<BackwardKind> kinds = {Q, Q, K, Q, K};
  const std::vector<long> n = {0, 1, 1, 2, 2};
  for (size_t i = 0; i < 5; ++i) {
    EXPECT_EQ(rec[i].kind, kinds[i]) << i;
    EXPECT_EQ(rec[i].variables, n[i]) << i;
  }
  pair_last_records(3);  // more than are held: unchanged
  EXPECT_EQ(backward_records()[1].variables, 1);
}

}  // namespace
}  // namespace diffcloth::collision
