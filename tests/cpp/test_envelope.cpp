// The blocks of the QR backward (core/collision/block_qr.h) and the envelope Cholesky of
// their normal matrices (envelope_cholesky.h): reverse Cuthill-McKee, the envelope order and
// panels, the factor and its solve, the three factorization routes against dense least
// squares, rank detection, independent blocks.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <initializer_list>
#include <numeric>
#include <vector>

#include "core/collision/block_qr.h"
#include "core/collision/envelope_cholesky.h"
#include "test_helpers.h"

namespace diffcloth::collision {
namespace {

// A block B (ne x k, compressed columns, rows sorted) as the QR backward builds it: each of k
// constraints touches 4 vertices among `reach` consecutive ones of V (a cloth's local
// contacts), the rows are the x, y, z of the vertices touched.
struct Block {
  long ne = 0, k = 0;
  std::vector<long> Bp, Bi;
  std::vector<double> Bx;
  Eigen::MatrixXd dense() const {
    Eigen::MatrixXd D = Eigen::MatrixXd::Zero(ne, k);
    for (long j = 0; j < k; ++j)
      for (long q = Bp[j]; q < Bp[j + 1]; ++q) D(Bi[q], j) = Bx[q];
    return D;
  }
};

Block contact_block(unsigned seed, long V, long k, long reach, long duplicate = -1) {
  test::Random rng(seed);
  std::vector<std::vector<std::pair<long, double>>> cols(k);  // (variable, value)
  std::vector<char> touched(3 * V, 0);
  for (long j = 0; j < k; ++j) {
    if (j == duplicate) {
      cols[j] = cols[0];
      continue;
    }
    const long base = rng.index(V - reach + 1);
    std::vector<long> verts(reach);
    std::iota(verts.begin(), verts.end(), base);
    for (long a = 0; a < 4; ++a) std::swap(verts[a], verts[a + rng.index(reach - a)]);
    verts.resize(4);
    std::sort(verts.begin(), verts.end());
    const Vec3 n = rng.vec3().normalized();
    const double w[4] = {1.0, -0.3, -0.3, -0.4};
    for (long a = 0; a < 4; ++a)
      for (int d = 0; d < 3; ++d) {
        const double scale = 1 / std::sqrt(rng.uniform(0.5, 1.5));  // W^-1/2
        cols[j].emplace_back(3 * verts[a] + d, w[a] * n[d] * scale);
        touched[3 * verts[a] + d] = 1;
      }
  }
  std::vector<long> row(3 * V, -1);  // rows of the variables touched, in order
  Block b;
  for (long e = 0; e < 3 * V; ++e)
    if (touched[e]) row[e] = b.ne++;
  b.k = k;
  b.Bp.push_back(0);
  for (const auto& c : cols) {
    for (const auto& [e, v] : c) b.Bi.push_back(row[e]), b.Bx.push_back(v);
    b.Bp.push_back(long(b.Bi.size()));
  }
  return b;
}

// Envelope pieces run in order on a fresh scratch, as the Cholesky route does.
void order_and_assemble(const Block& b, EnvelopeScratch& w) {
  vertex_groups(b.ne, b.k, b.Bp, b.Bi, b.Bx, w);
  envelope_order(b.k, w);
  assemble_normal_matrix(b.ne, w);
}

Eigen::MatrixXd permuted_normal_matrix(const Block& b, const std::vector<long>& perm) {
  const Eigen::MatrixXd B = b.dense();
  Eigen::MatrixXd BP(b.ne, b.k);
  for (long i = 0; i < b.k; ++i) BP.col(i) = B.col(perm[i]);
  return BP.transpose() * BP;
}

long bandwidth(const std::vector<long>& ap, const std::vector<long>& ai,
               const std::vector<long>& perm) {
  std::vector<long> pos(perm.size());
  for (size_t p = 0; p < perm.size(); ++p) pos[perm[p]] = long(p);
  long bw = 0;
  for (size_t v = 0; v + 1 < ap.size(); ++v)
    for (long q = ap[v]; q < ap[v + 1]; ++q) bw = std::max(bw, std::abs(pos[v] - pos[ai[q]]));
  return bw;
}

bool is_permutation(std::vector<long> perm, long k) {
  std::sort(perm.begin(), perm.end());
  std::vector<long> id(k);
  std::iota(id.begin(), id.end(), 0L);
  return perm == id;
}

TEST(ReverseCuthillMcKee, ShuffledPathGetsBandwidthOne) {
  const long k = 30;
  std::vector<long> label(k);
  std::iota(label.begin(), label.end(), 0L);
  test::Random rng(1);
  for (long i = k - 1; i > 0; --i) std::swap(label[i], label[rng.index(i + 1)]);
  std::vector<std::vector<long>> adj(k);
  for (long i = 0; i + 1 < k; ++i)
    adj[label[i]].push_back(label[i + 1]), adj[label[i + 1]].push_back(label[i]);
  std::vector<long> ap = {0}, ai;
  for (const auto& a : adj) ai.insert(ai.end(), a.begin(), a.end()), ap.push_back(long(ai.size()));
  std::vector<long> identity(k);
  std::iota(identity.begin(), identity.end(), 0L);
  ASSERT_GT(bandwidth(ap, ai, identity), 1);
  const std::vector<long> perm = reverse_cuthill_mckee(k, ap, ai);
  ASSERT_TRUE(is_permutation(perm, k));
  EXPECT_EQ(bandwidth(ap, ai, perm), 1);
}

TEST(ReverseCuthillMcKee, OrdersEveryComponentContiguously) {
  // Two triangles {0, 2, 4}, {1, 3, 5} and the isolated node 6.
  const std::vector<long> ap = {0, 2, 4, 6, 8, 10, 12, 12};
  const std::vector<long> ai = {2, 4, 3, 5, 0, 4, 1, 5, 0, 2, 1, 3};
  const std::vector<long> perm = reverse_cuthill_mckee(7, ap, ai);
  ASSERT_TRUE(is_permutation(perm, 7));
  std::vector<long> comp(7);
  for (size_t p = 0; p < 7; ++p) comp[p] = perm[p] == 6 ? 2 : perm[p] % 2;
  long changes = 0;
  for (size_t p = 1; p < 7; ++p) changes += comp[p] != comp[p - 1];
  EXPECT_EQ(changes, 2);
}

TEST(EnvelopeOrder, EnvelopeHoldsTheNormalMatrix) {
  const Block b = contact_block(2, 60, 70, 8);
  EnvelopeScratch w;
  order_and_assemble(b, w);
  ASSERT_TRUE(is_permutation(w.perm, b.k));
  for (long i = 0; i < b.k; ++i) EXPECT_EQ(w.inv[w.perm[i]], i);
  const Eigen::MatrixXd S = permuted_normal_matrix(b, w.perm);
  long inside = 0, total = 0;
  for (long i = 0; i < b.k; ++i) {
    ASSERT_LE(w.first[i], i);
    for (long j = 0; j <= i; ++j) {
      if (S(i, j) != 0) {
        EXPECT_GE(j, w.first[i]) << "entry (" << i << ", " << j << ")";
      }
      if (j >= w.first[i]) {
        EXPECT_NEAR(panel_at(w, i, j), S(i, j), 1e-13);
        ++inside;
      }
      ++total;
    }
  }
  EXPECT_LT(inside, total / 2);  // the banded block keeps a small envelope
}

TEST(EnvelopeCholesky, FactorReproducesTheMatrixAndSolves) {
  const Block b = contact_block(3, 60, 70, 8);
  EnvelopeScratch w;
  order_and_assemble(b, w);
  const Eigen::MatrixXd S = permuted_normal_matrix(b, w.perm);
  ASSERT_TRUE(envelope_cholesky(b.k, 0.0, w));
  Eigen::MatrixXd L = Eigen::MatrixXd::Zero(b.k, b.k);
  for (long i = 0; i < b.k; ++i)
    for (long c = w.panel_first[i / kPanelRows]; c <= i; ++c) L(i, c) = panel_at(w, i, c);
  for (long i = 0; i < b.k; ++i) EXPECT_NEAR(w.inv_diag[i] * L(i, i), 1.0, 1e-14);
  EXPECT_LT((L * L.transpose() - S).norm(), 1e-12 * S.norm());
  const Eigen::VectorXd rhs = test::Random(4).vector(b.k);
  std::vector<double> t(rhs.data(), rhs.data() + b.k);
  envelope_solve(b.k, w, t);
  EXPECT_LT((S * Eigen::Map<Eigen::VectorXd>(t.data(), b.k) - rhs).norm(), 1e-10 * rhs.norm());
}

TEST(EnvelopeCholesky, RejectsAPivotBelowTheTolerance) {
  const Block b = contact_block(5, 30, 20, 6);
  EnvelopeScratch w;
  order_and_assemble(b, w);
  EXPECT_FALSE(envelope_cholesky(b.k, 1e6, w));
}

// The least-squares solution mu = argmin |B mu - y| (dense), and a block route's, in the
// block's column order.
Eigen::VectorXd least_squares(const Block& b, const Eigen::VectorXd& y) {
  return b.dense().colPivHouseholderQr().solve(y);
}
Eigen::VectorXd route_solution(const BlockQR& f) {
  Eigen::VectorXd mu1, mu = Eigen::VectorXd::Zero(long(f.perm.size()));
  block_solves(f, mu1, nullptr, Eigen::VectorXd());
  for (long j = 0; j < f.rank; ++j) mu[f.perm[j]] = mu1[j];
  return mu;
}

TEST(BlockQR, EveryRouteGivesTheLeastSquaresSolution) {
  const Block b = contact_block(6, 60, 70, 8);
  const Eigen::VectorXd y = test::Random(7).vector(b.ne);
  const Eigen::VectorXd ref = least_squares(b, y);
  BlockQR chol;
  ASSERT_TRUE(cholesky_block_qr(b.ne, b.k, b.Bp, b.Bi, b.Bx, y, chol));
  EXPECT_EQ(chol.route, BlockQR::Route::Solved);
  const BlockQR sparse = sparse_block_qr(b.ne, b.k, b.Bp, b.Bi, b.Bx, y);
  const BlockQR dense = dense_block_qr(b.dense(), y);
  for (const BlockQR* f : std::initializer_list<const BlockQR*>{&chol, &sparse, &dense}) {
    EXPECT_EQ(f->rank, b.k);
    EXPECT_LT((route_solution(*f) - ref).norm(), 1e-9 * ref.norm());
  }
  EXPECT_EQ(factor_block(b.ne, b.k, b.Bp, b.Bi, b.Bx, y).route, BlockQR::Route::Solved);
  const Block small = contact_block(8, 6, 3, 6);  // ne k^2 within kDenseQRFlops
  EXPECT_EQ(
      factor_block(small.ne, small.k, small.Bp, small.Bi, small.Bx, Eigen::VectorXd::Ones(small.ne))
          .route,
      BlockQR::Route::Dense);
}

TEST(BlockQR, DuplicateColumnIsFoundByTheRankRevealingRoutes) {
  const Block b = contact_block(9, 60, 70, 8, /*duplicate=*/40);  // column 40 = column 0
  const Eigen::VectorXd y = test::Random(10).vector(b.ne);
  BlockQR chol;
  EXPECT_FALSE(cholesky_block_qr(b.ne, b.k, b.Bp, b.Bi, b.Bx, y, chol));
  const BlockQR f = factor_block(b.ne, b.k, b.Bp, b.Bi, b.Bx, y);  // falls back to SPQR
  EXPECT_EQ(f.route, BlockQR::Route::Sparse);
  EXPECT_EQ(f.rank, b.k - 1);
  EXPECT_EQ(dense_block_qr(b.dense(), y).rank, b.k - 1);
  // Its residual is the least-squares residual of B without the copy (the same range).
  Eigen::MatrixXd kept(b.ne, b.k - 1);
  kept << b.dense().leftCols(40), b.dense().rightCols(b.k - 41);
  const Eigen::VectorXd r_ref = kept * kept.householderQr().solve(y) - y;
  EXPECT_NEAR((b.dense() * route_solution(f) - y).norm(), r_ref.norm(), 1e-9);
}

TEST(IndependentBlocks, ConstraintsSplitByTheVariablesTheyShare) {
  Eigen::MatrixXd D = Eigen::MatrixXd::Zero(5, 8);
  D(0, 0) = D(0, 1) = 1;  // rows 0, 1 share variable 1; rows 3, 4 share variable 7
  D(1, 1) = D(1, 2) = 1;
  D(2, 5) = 1;
  D(3, 6) = D(3, 7) = 1;
  D(4, 7) = 1;
  const SparseRowMatrix G = D.sparseView();
  const Blocks blocks = independent_blocks(G, {0, 1, 2, 3, 4}, 8);
  EXPECT_EQ(blocks.start, (std::vector<long>{0, 2, 3, 5}));
  EXPECT_EQ(blocks.members, (std::vector<long>{0, 1, 2, 3, 4}));
  const Blocks some = independent_blocks(G, {4, 2, 0}, 8);  // positions in `act`
  EXPECT_EQ(some.start, (std::vector<long>{0, 1, 2, 3}));
}

}  // namespace
}  // namespace diffcloth::collision
