// The element loops of core/energies/energy.h, which run in blocks of elements: map_elements
// hands every element a zeroed output and adds them in element order, and assemble_elements
// gives the same bits as the local matrices of all elements scattered at once, across block
// boundaries and whatever order the parallel runner takes the chunks in.
#include <gtest/gtest.h>

#include <vector>

#include "core/energies/energy.h"
#include "test_helpers.h"

namespace diffcloth {
namespace {

using test::Random;

// A runner that takes the chunks (of `grain` items) last first, as a parallel one might.
void reversed_chunks(int64_t n, int64_t grain, const std::function<void(int64_t, int64_t)>& fn) {
  const int64_t g = std::max<int64_t>(grain, 1);
  for (int64_t begin = ((n - 1) / g) * g; begin >= 0; begin -= g) fn(begin, std::min(n, begin + g));
}

struct Out {
  double a[40];  // 320 bytes: several blocks over the counts below
  int seen;
};

TEST(ElementLoops, MapElementsZeroesEveryOutputAndAddsInElementOrder) {
  const int64_t block = elements_per_block(sizeof(Out));
  ASSERT_GT(block, 0);
  for (const ParallelFor& pfor : {ParallelFor(serial_loop), ParallelFor(reversed_chunks)}) {
    for (const int64_t count : {int64_t{0}, int64_t{1}, block - 1, block, 3 * block + 17}) {
      std::vector<int64_t> order;
      std::vector<double> sums;
      bool zeroed = true;
      map_elements<Out>(
          pfor, count,
          [&](int64_t e, Out& o) {
            for (double v : o.a) zeroed = zeroed && v == 0.0;
            zeroed = zeroed && o.seen == 0;
            for (int k = 0; k < 40; ++k) o.a[k] = static_cast<double>(e) + 0.25 * k;
            o.seen = 1;
          },
          [&](int64_t e, const Out& o) {
            order.push_back(e);
            sums.push_back(o.a[0] + o.a[39]);
          });
      EXPECT_TRUE(zeroed) << count;
      ASSERT_EQ(static_cast<int64_t>(order.size()), count);
      for (int64_t e = 0; e < count; ++e) {
        EXPECT_EQ(order[e], e);
        EXPECT_EQ(sums[e], 2.0 * e + 9.75);
      }
    }
  }
}

TEST(ElementLoops, BlockwiseAssemblyEqualsTheWholeScatterBitForBit) {
  constexpr int NV = 3, nd = 3 * NV;
  const int64_t block = elements_per_block(8 * (nd * nd + nd));
  const int64_t count = 2 * block + 5, num_vertices = 50, num_blocks = 200;
  Random rng(11);
  std::vector<int64_t> verts(NV * count), blk(NV * NV * count);
  for (auto& v : verts) v = rng.index(num_vertices);
  for (auto& b : blk) b = rng.uniform() < 0.1 ? -1 : rng.index(num_blocks);
  auto local = [](int64_t e, double* K, double* r) {
    for (int k = 0; k < nd * nd; ++k) K[k] = 1.0 / (1.0 + e + 0.37 * k);
    for (int k = 0; k < nd; ++k) r[k] = 0.1 * (e % 7) - 1.0 / (3.0 + k);
  };
  std::vector<double> K(nd * nd * count), r(nd * count);
  for (int64_t e = 0; e < count; ++e) local(e, &K[nd * nd * e], &r[nd * e]);
  std::vector<double> want_blocks(9 * num_blocks, 0.5), want_rhs(3 * num_vertices, -0.5);
  scatter_elements<NV>(count, verts.data(), blk.data(), K.data(), r.data(), want_blocks.data(),
                       want_rhs.data());
  for (const ParallelFor& pfor : {ParallelFor(serial_loop), ParallelFor(reversed_chunks)}) {
    std::vector<double> blocks(9 * num_blocks, 0.5), rhs(3 * num_vertices, -0.5);
    assemble_elements<NV>(pfor, count, verts.data(), blk.data(), blocks.data(), rhs.data(), local);
    EXPECT_EQ(blocks, want_blocks);
    EXPECT_EQ(rhs, want_rhs);
  }
}

}  // namespace
}  // namespace diffcloth
