#include "core/collision/qr_backward.h"

#include <SuiteSparseQR.hpp>

#include <algorithm>
#include <cmath>
#include <limits>
#include <chrono>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/collision/cholmod_workspace.h"
#include "core/collision/stats.h"
#include "core/collision/union_find.h"

namespace diffcloth::collision {

namespace {

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

void check_sizes(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                 const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z) {
  if (G.cols() != mass.size() || grad_z.size() != mass.size() || lambda.size() != G.rows())
    throw std::invalid_argument("projection backward: expected mass (n,), grad_z (n,), G (m, n), "
                                "lambda (m,); got n = " + std::to_string(mass.size()) +
                                ", grad_z " + std::to_string(grad_z.size()) + ", G (" +
                                std::to_string(G.rows()) + ", " + std::to_string(G.cols()) +
                                "), lambda " + std::to_string(lambda.size()));
}

// The columns of B = W^-1/2 G_A^T that share no row with the others form a diagonal block of
// B (after permutation), and the QR of B is the QR of each block: the active constraints split
// into groups linked by common variables. Block b is members[start[b]..start[b+1]) (positions
// in act, increasing).
struct Blocks {
  std::vector<long> members, start;
};

Blocks independent_blocks(const SparseRowMatrix& G, const std::vector<long>& act, long n) {
  const long k = long(act.size());
  Blocks out;
  out.members.resize(size_t(k));
  for (long j = 0; j < k; ++j) out.members[j] = j;
  if (k <= 1) {
    out.start = k == 0 ? std::vector<long>{0} : std::vector<long>{0, k};
    return out;
  }
  std::vector<long> parent(k), first(n, -1);
  for (long j = 0; j < k; ++j) parent[j] = j;
  for (long j = 0; j < k; ++j) {
    long rj = j, last = -1;  // j's root, kept current; the x, y, z of a vertex repeat `f`
    for (SparseRowMatrix::InnerIterator it(G, act[j]); it; ++it) {
      long& f = first[it.col()];
      if (f < 0) {
        f = j;
      } else if (f != last) {
        last = f;
        const long rf = union_find_root(parent, f);
        if (rf < rj) parent[rj] = rf, rj = rf;
        else if (rf > rj) parent[rf] = rj;
      }
    }
  }
  // Blocks in the order of their first member (a root is its block's smallest member), then a
  // counting sort of the members by block.
  std::vector<long>& slot = first;
  slot.assign(size_t(k), -1);
  long nb = 0;
  for (long j = 0; j < k; ++j) {
    const long root = union_find_root(parent, j);
    if (slot[root] < 0) slot[root] = nb++;
    parent[j] = root;
  }
  out.start.assign(size_t(nb + 1), 0);
  for (long j = 0; j < k; ++j) ++out.start[slot[parent[j]] + 1];
  for (long b = 0; b < nb; ++b) out.start[b + 1] += out.start[b];
  std::vector<long> next(out.start.begin(), out.start.end() - 1);
  for (long j = 0; j < k; ++j) out.members[next[slot[parent[j]]]++] = j;
  return out;
}

// One block's factorization B P = Q [R11 R12; 0 0] (R11 r x r), as the pieces the adjoint
// needs: the column order P, c = (Q^T y)[0:r] and R = [R11 R12].
struct BlockQR {
  long rank = 0;
  std::vector<long> perm;             // block column order, leading `rank` independent
  Eigen::VectorXd c;                  // (rank,)
  Eigen::MatrixXd dense_r;            // dense route: rank x k
  Eigen::SparseMatrix<double, Eigen::ColMajor, long> sparse_r;  // sparse route: rank x k
  enum class Route { Dense, Sparse, Solved } route = Route::Dense;  // Solved: c = mu1, rank = k
};

// Up to this many flops (ne k^2) a block goes to the dense column-pivoted Householder QR, which
// reveals rank by itself; larger ones take the Cholesky route (SPQR when that fails).
constexpr long kDenseQRFlops = 24000;

// SPQR's default rank tolerance, 20 (ne + k) eps max column norm, used by both routes.
double rank_tolerance(long ne, long k, double max_col_norm) {
  return 20.0 * double(ne + k) * std::numeric_limits<double>::epsilon() * max_col_norm;
}

BlockQR dense_block_qr(const Eigen::MatrixXd& B, const Eigen::VectorXd& y) {
  BlockQR out;
  const long ne = B.rows(), k = B.cols();
  Eigen::ColPivHouseholderQR<Eigen::MatrixXd> qr(B);
  const double max_norm = B.colwise().norm().maxCoeff();
  const double tol = rank_tolerance(ne, k, max_norm);
  const auto& QR = qr.matrixQR();
  long r = 0;
  while (r < std::min(ne, k) && std::abs(QR(r, r)) > tol) ++r;
  out.rank = r;
  out.perm.resize(k);
  for (long j = 0; j < k; ++j) out.perm[j] = qr.colsPermutation().indices()[j];
  out.c = (qr.householderQ().adjoint() * y).head(r);
  out.dense_r = QR.topRows(r).triangularView<Eigen::Upper>();
  return out;
}

BlockQR sparse_block_qr(cholmod_sparse* B, cholmod_dense* Y, cholmod_common* cc) {
  const long k = long(B->ncol);
  cholmod_dense* C = nullptr;
  cholmod_sparse* R = nullptr;
  SuiteSparse_long* E = nullptr;
  const SuiteSparse_long r =
      SuiteSparseQR<double>(SPQR_ORDERING_DEFAULT, SPQR_DEFAULT_TOL, k, B, Y, &C, &R, &E, cc);
  if (r < 0 || !C || !R) {
    cholmod_l_free_dense(&C, cc);
    cholmod_l_free_sparse(&R, cc);
    if (E) cholmod_l_free(k, sizeof(SuiteSparse_long), E, cc);
    throw std::runtime_error("qr_backward: SPQR failed (status " + std::to_string(cc->status) +
                             ")");
  }
  BlockQR out;
  out.route = BlockQR::Route::Sparse;
  out.rank = r;
  out.perm.resize(k);
  for (long j = 0; j < k; ++j) out.perm[j] = E ? long(E[j]) : j;
  out.c = Eigen::Map<Eigen::VectorXd>(static_cast<double*>(C->x), r);
  // The leading r rows of R (R is e x k in CSC, columns sorted), kept sparse.
  out.sparse_r.resize(r, k);
  auto* Rp = static_cast<SuiteSparse_long*>(R->p);
  auto* Ri = static_cast<SuiteSparse_long*>(R->i);
  auto* Rx = static_cast<double*>(R->x);
  std::vector<Eigen::Triplet<double, long>> trip;
  trip.reserve(size_t(Rp[k]));
  for (long j = 0; j < k; ++j)
    for (SuiteSparse_long q = Rp[j]; q < Rp[j + 1]; ++q)
      if (Ri[q] < r) trip.emplace_back(long(Ri[q]), j, Rx[q]);
  out.sparse_r.setFromTriplets(trip.begin(), trip.end());
  cholmod_l_free_dense(&C, cc);
  cholmod_l_free_sparse(&R, cc);
  if (E) cholmod_l_free(k, sizeof(SuiteSparse_long), E, cc);
  return out;
}

// Reverse Cuthill-McKee order of a symmetric pattern given as adjacency lists (CSR, no
// diagonal): breadth-first from a pseudo-peripheral node of each component (one George-Liu
// step), neighbours by increasing degree, then reversed. It keeps the envelope (the band under the first entry of
// each row) small. Returns perm with perm[new] = old.
std::vector<long> reverse_cuthill_mckee(long k, const std::vector<long>& ap,
                                        const std::vector<long>& ai) {
  std::vector<long> perm, degree(k), order, level(k, -1);
  perm.reserve(size_t(k));
  std::vector<char> done(k, 0);
  for (long v = 0; v < k; ++v) degree[v] = ap[v + 1] - ap[v];
  // Breadth-first from root over the nodes not done; returns the depth, `order` the visit
  // order (with `sorted`, neighbours by increasing degree; the search for a root needs only
  // the levels). `level` is reset afterwards.
  auto bfs = [&](long root, bool sorted) {
    order.clear();
    order.push_back(root);
    level[root] = 0;
    for (size_t head = 0; head < order.size(); ++head) {
      const long v = order[head];
      const size_t begin = order.size();
      for (long q = ap[v]; q < ap[v + 1]; ++q) {
        const long u = ai[q];
        if (!done[u] && level[u] < 0) level[u] = level[v] + 1, order.push_back(u);
      }
      if (!sorted) continue;
      for (size_t a = begin + 1; a < order.size(); ++a)  // insertion sort: lists are short
        for (size_t b = a; b > begin && degree[order[b]] < degree[order[b - 1]]; --b)
          std::swap(order[b], order[b - 1]);
    }
    const long depth = level[order.back()];
    return depth;
  };
  auto reset = [&]() {
    for (long v : order) level[v] = -1;
  };
  for (long start = 0; start < k; ++start) {
    if (done[start]) continue;
    // From a lowest-degree node not yet ordered (a block is one component, so this is its
    // lowest), then once more from the lowest-degree node of the last level reached (one
    // George-Liu step towards a pseudo-peripheral root).
    long root = start;
    for (long v = start; v < k; ++v)
      if (!done[v] && degree[v] < degree[root]) root = v;
    const long depth = bfs(root, true);
    long cand = -1;
    for (size_t q = order.size(); q-- > 0 && level[order[q]] == depth;)
      if (cand < 0 || degree[order[q]] < degree[cand]) cand = order[q];
    reset();
    bfs(cand, true);
    for (long v : order) done[v] = 1;
    reset();
    perm.insert(perm.end(), order.rbegin(), order.rend());
  }
  return perm;
}

// Working memory of the Cholesky route, kept per thread: these calls come in thousands, and
// fresh buffers of this size cost more in page faults than the arithmetic.
struct EnvelopeScratch {
  // B by rows (CSR), row groups (rows with one pattern: the x, y and z of a vertex), the
  // groups each column touches (jgp, jgi) and the group graph (gap, gai).
  std::vector<long> rp, rc, next, lead, gid, glead, jgp, jgi, gap, gai;
  std::vector<long> gpos, gmin, key, tmp, perm, inv, first, cols;
  std::vector<double> rv, inv_diag, t, mu, res;
  std::vector<long> panel_first, panel_off, row_base;
  std::vector<double, Eigen::aligned_allocator<double>> X;  // panels; aligned: columns are vectors
};

// B by rows and its row groups. A group's rows share one pattern: the constraints on that
// vertex, and any two of them share a nonzero of B^T B.
void vertex_groups(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                   const std::vector<double>& Bx, EnvelopeScratch& w) {
  const long nnz = Bp[k];
  auto &rp = w.rp, &rc = w.rc, &next = w.next, &lead = w.lead, &gid = w.gid;
  rp.assign(ne + 1, 0);
  rc.resize(nnz);
  w.rv.resize(nnz);
  for (long q = 0; q < nnz; ++q) ++rp[Bi[q] + 1];
  for (long e = 0; e < ne; ++e) rp[e + 1] += rp[e];
  next.assign(rp.begin(), rp.end() - 1);
  for (long j = 0; j < k; ++j)  // rows come out sorted by column
    for (long q = Bp[j]; q < Bp[j + 1]; ++q) rc[next[Bi[q]]] = j, w.rv[next[Bi[q]]++] = Bx[q];
  lead.resize(ne);
  gid.resize(ne);
  w.glead.clear();
  for (long e = 0; e < ne; ++e) {
    const long len = rp[e + 1] - rp[e];
    const bool same = e > 0 && e - lead[e - 1] < 3 && len == rp[e] - rp[e - 1] &&
                      std::equal(rc.begin() + rp[e], rc.begin() + rp[e + 1], rc.begin() + rp[e - 1]);
    lead[e] = same ? lead[e - 1] : e;
    if (!same) w.glead.push_back(e);
    gid[e] = long(w.glead.size()) - 1;
  }
  w.jgp.resize(k + 1);
  w.jgi.clear();
  w.jgp[0] = 0;
  for (long j = 0; j < k; ++j) {
    for (long q = Bp[j]; q < Bp[j + 1]; ++q)
      if (lead[Bi[q]] == Bi[q]) w.jgi.push_back(gid[Bi[q]]);
    w.jgp[j + 1] = long(w.jgi.size());
  }
}

// Rows of the envelope factor held together: one vector register of doubles with AVX-512.
constexpr long kPanelRows = 8;
// Panels beyond this many entries (1 GiB) are not built; the thread keeps at most 32 MiB of
// them between calls.
constexpr long kMaxPanelEntries = long(1) << 27;
constexpr size_t kKeptPanelEntries = size_t(1) << 22;

// An order of the columns for a small envelope of B^T B, from the group graph (much smaller
// than the graph of B^T B: a vertex per group, linked when a constraint touches both): reverse
// Cuthill-McKee on the groups, then the constraints by the last group they touch, ties by the
// first. Fills perm (perm[new] = old), inv, the envelope (row i spans columns first[i]..i) and
// the panels that hold it.
void envelope_order(long k, EnvelopeScratch& w) {
  const long ng = long(w.glead.size());
  const auto &rp = w.rp, &rc = w.rc, &glead = w.glead, &jgp = w.jgp, &jgi = w.jgi;
  auto &next = w.next, &gap = w.gap, &gai = w.gai, &gpos = w.gpos, &key = w.key;
  auto &perm = w.perm, &inv = w.inv, &tmp = w.tmp, &first = w.first;
  // Each constraint links every pair of its groups (a pair may repeat: the order only needs
  // the links, and repeats weigh the degrees a little).
  gap.assign(ng + 1, 0);
  for (long j = 0; j < k; ++j)
    for (long q = jgp[j]; q < jgp[j + 1]; ++q) gap[jgi[q] + 1] += jgp[j + 1] - jgp[j] - 1;
  for (long g = 0; g < ng; ++g) gap[g + 1] += gap[g];
  gai.resize(size_t(gap[ng]));
  next.assign(gap.begin(), gap.end() - 1);  // next free slot of each group
  for (long j = 0; j < k; ++j)
    for (long qa = jgp[j]; qa < jgp[j + 1]; ++qa)
      for (long qb = jgp[j]; qb < jgp[j + 1]; ++qb)
        if (qa != qb) gai[next[jgi[qa]]++] = jgi[qb];
  const std::vector<long> gperm = reverse_cuthill_mckee(ng, gap, gai);
  gpos.resize(ng);
  for (long p = 0; p < ng; ++p) gpos[gperm[p]] = p;
  // Two stable counting sorts: by the first group touched, then by the last.
  inv.resize(k);
  tmp.resize(k);
  perm.resize(k);
  for (int pass = 0; pass < 2; ++pass) {
    key.assign(ng + 1, 0);
    for (long j = 0; j < k; ++j) {
      long lo = ng, hi = 0;
      for (long q = jgp[j]; q < jgp[j + 1]; ++q)
        lo = std::min(lo, gpos[jgi[q]]), hi = std::max(hi, gpos[jgi[q]]);
      inv[j] = pass == 0 ? lo : hi;
      ++key[inv[j] + 1];
    }
    for (long p = 0; p < ng; ++p) key[p + 1] += key[p];
    if (pass == 0) {
      for (long j = 0; j < k; ++j) tmp[key[inv[j]]++] = j;
    } else {
      for (long a = 0; a < k; ++a) perm[key[inv[tmp[a]]]++] = tmp[a];
    }
  }
  for (long i = 0; i < k; ++i) inv[perm[i]] = i;
  // Row i starts at the earliest constraint that shares a group with it.
  auto& gmin = w.gmin;
  gmin.assign(ng, k);
  for (long g = 0; g < ng; ++g)
    for (long t = rp[glead[g]]; t < rp[glead[g] + 1]; ++t) gmin[g] = std::min(gmin[g], inv[rc[t]]);
  first.resize(k);
  for (long i = 0; i < k; ++i) {
    long f = i;
    for (long q = jgp[perm[i]]; q < jgp[perm[i] + 1]; ++q) f = std::min(f, gmin[jgi[q]]);
    first[i] = f;
  }
  // The panels: block b (rows 8b..8b+7) spans columns panel_first[b] (its rows' earliest
  // first) to 8b+7, column-major, from panel_off[b].
  const long nblocks = (k + kPanelRows - 1) / kPanelRows;
  auto &pf = w.panel_first, &po = w.panel_off;
  pf.resize(nblocks);
  po.resize(nblocks + 1);
  po[0] = 0;
  for (long b = 0; b < nblocks; ++b) {
    const long I = b * kPanelRows;
    long f = I;
    for (long i = I; i < std::min(k, I + kPanelRows); ++i) f = std::min(f, first[i]);
    pf[b] = f;
    po[b + 1] = po[b] + (I + kPanelRows - f) * kPanelRows;
  }
  // Element (i, c) of the panels is at row_base[i] + c kPanelRows.
  w.row_base.resize(k);
  for (long i = 0; i < k; ++i) {
    const long b = i / kPanelRows;
    w.row_base[i] = po[b] - pf[b] * kPanelRows + i % kPanelRows;
  }
}

// Element (i, c) of the panels (c >= first[i]).
inline double& panel_at(EnvelopeScratch& w, long i, long c) {
  return w.X[size_t(w.row_base[i] + c * kPanelRows)];
}

// The lower triangle of P^T B^T B P into the panels, a group at a time: the group's rows
// contribute B(e, a) B(e, b) to every pair of its constraints.
void assemble_normal_matrix(long ne, EnvelopeScratch& w) {
  const auto &rp = w.rp, &rc = w.rc, &lead = w.lead, &inv = w.inv;
  const auto& rv = w.rv;
  auto& cols = w.cols;
  w.X.assign(size_t(w.panel_off.back()), 0.0);
  double* const X = w.X.data();
  const long* const row_base = w.row_base.data();
  for (long e0 : w.glead) {
    long size = 1;
    while (size < 3 && e0 + size < ne && lead[e0 + size] == e0) ++size;
    const long base = rp[e0], len = rp[e0 + 1] - base;
    cols.resize(len);
    for (long t = 0; t < len; ++t) cols[t] = inv[rc[base + t]];
    // Up to three rows; missing ones repeat the first with weight 0 (no branch in the loop).
    const double* v0 = &rv[base];
    const double* v1 = &rv[rp[e0 + std::min(size, 2L) - 1]];
    const double* v2 = &rv[rp[e0 + size - 1]];
    const double w1 = size > 1 ? 1.0 : 0.0, w2 = size > 2 ? 1.0 : 0.0;
    for (long ta = 0; ta < len; ++ta) {
      const long a = cols[ta];
      for (long tb = 0; tb <= ta; ++tb) {
        const long b = cols[tb];
        X[row_base[std::max(a, b)] + std::min(a, b) * kPanelRows] +=
            v0[ta] * v0[tb] + w1 * v1[ta] * v1[tb] + w2 * v2[ta] * v2[tb];
      }
    }
  }
}

// Cholesky factor L L^T of the envelope matrix in the panels, in place: the current block's
// rows against the rows of each earlier block it reaches are an 8 x 8 product over their
// common columns then a triangular solve with that block's diagonal, all in whole vectors.
// The diagonal blocks end lower triangular (upper part zero). False if a pivot is not
// positive or its square root does not clear `tol`.
bool envelope_cholesky(long k, double tol, EnvelopeScratch& w) {
  constexpr long R = kPanelRows;
  using Vec = Eigen::Matrix<double, R, 1>;
  using Mat = Eigen::Matrix<double, R, R>;
  using ConstVec = Eigen::Map<const Vec, Eigen::AlignedMax>;
  const auto &pf = w.panel_first, &po = w.panel_off;
  auto& inv_diag = w.inv_diag;
  inv_diag.resize(k);
  double* const X = w.X.data();
  // Column c of block bi's panel (c >= pf[bi]); its offset is a multiple of 64 bytes.
  auto col = [&](long bi, long c) { return X + po[bi] + (c - pf[bi]) * R; };
  const long nblocks = long(pf.size());
  for (long bi = 0; bi < nblocks; ++bi) {
    const long I = bi * R, nb = std::min(R, k - I), f = pf[bi];
    // Against each earlier block b (rows J..J+7):
    // X(:, J+u) = (S(:, J+u) - sum_c X(:, c) L(J+u, c)) / L(J+u, J+u).
    for (long b = f / R; b < bi; ++b) {
      const long J = b * R, c_lo = std::max(f, pf[b]), u0 = std::max(0L, f - J);
      Mat acc = Mat::Zero();
      for (long c = c_lo; c < J; ++c) {
        const ConstVec x(col(bi, c));
        const double* p = col(b, c);  // p[u] = L(J + u, c)
        for (int u = 0; u < R; ++u) acc.col(u) += x * p[u];
      }
      for (long u = u0; u < R; ++u) {
        Eigen::Map<Vec, Eigen::AlignedMax> xu(col(bi, J + u));
        Vec s = xu - acc.col(u);
        for (long v = u0; v < u; ++v) s -= ConstVec(col(bi, J + v)) * col(b, J + v)[u];
        xu = s * inv_diag[J + u];
      }
    }
    // The diagonal block: D = S(block, block) - X_left X_left^T, then its own Cholesky.
    Mat D = Mat::Zero();
    for (long c = f; c < I; ++c) {
      const ConstVec x(col(bi, c));
      for (int b = 0; b < R; ++b) D.col(b) -= x * x[b];
    }
    for (long a = 0; a < nb; ++a) {
      for (long b = 0; b < a; ++b) {
        double s = D(a, b) + col(bi, I + b)[a];
        for (long c = 0; c < b; ++c) s -= D(a, c) * D(b, c);
        D(a, b) = s * inv_diag[I + b];
      }
      double d = D(a, a) + col(bi, I + a)[a];
      for (long c = 0; c < a; ++c) d -= D(a, c) * D(a, c);
      if (!(d > 0) || !(std::sqrt(d) > tol)) return false;
      D(a, a) = std::sqrt(d);
      inv_diag[I + a] = 1 / D(a, a);
    }
    for (long b = 0; b < nb; ++b)
      for (long a = 0; a < R; ++a) col(bi, I + b)[a] = a >= b && a < nb ? D(a, b) : 0.0;
  }
  return true;
}

// t <- (L L^T)^-1 t with the panel factor, a block of rows at a time: the part left of each
// diagonal block is a product with whole columns of its panel.
void envelope_solve(long k, const EnvelopeScratch& w, std::vector<double>& t) {
  constexpr long R = kPanelRows;
  using Vec = Eigen::Matrix<double, R, 1>;
  using ConstVec = Eigen::Map<const Vec, Eigen::AlignedMax>;
  const auto &pf = w.panel_first, &po = w.panel_off;
  const long nblocks = long(pf.size());
  for (long bi = 0; bi < nblocks; ++bi) {  // L t' = t
    const long I = bi * R, nb = std::min(R, k - I), f = pf[bi];
    const double* P = w.X.data() + po[bi] - f * R;  // column c at P + c R
    Vec u0 = Vec::Zero(), u1 = Vec::Zero();
    long c = f;
    for (; c + 1 < I; c += 2) u0 += ConstVec(P + c * R) * t[c], u1 += ConstVec(P + (c + 1) * R) * t[c + 1];
    if (c < I) u0 += ConstVec(P + c * R) * t[c];
    u0 += u1;
    for (long a = 0; a < nb; ++a) {
      double s = t[I + a] - u0[a];
      for (long b = 0; b < a; ++b) s -= P[(I + b) * R + a] * t[I + b];
      t[I + a] = s * w.inv_diag[I + a];
    }
  }
  for (long bi = nblocks - 1; bi >= 0; --bi) {  // L^T t'' = t'
    const long I = bi * R, nb = std::min(R, k - I), f = pf[bi];
    const double* P = w.X.data() + po[bi] - f * R;
    Vec tb = Vec::Zero();
    for (long a = nb - 1; a >= 0; --a) {
      double s = t[I + a];
      for (long b = a + 1; b < nb; ++b) s -= P[(I + a) * R + b] * tb[b];
      tb[a] = s * w.inv_diag[I + a];
      t[I + a] = tb[a];
    }
    for (long c = f; c < I; ++c) t[c] -= ConstVec(P + c * R).dot(tb);
  }
}

// Cholesky QR of a block B (ne x k, CSC): R^T R = P^T B^T B P, factored as a dense envelope
// Cholesky in an order from B's vertex groups, so R is B's QR factor up to the signs of its
// rows, and mu1 = R^-1 Q^T y solves the semi-normal equations B^T B mu1 = B^T y, with one
// correction step (corrected semi-normal equations: as accurate as the Householder route while
// cond(B) is far below 1/sqrt(eps)). It cannot reveal rank, so it returns false (and the caller
// takes SPQR) unless every pivot is positive and every |R_jj| clears SPQR's rank tolerance by
// a wide margin; then out.c = mu1 in the block's column order.
bool cholesky_block_qr(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                       const std::vector<double>& Bx, const Eigen::VectorXd& y, BlockQR& out) {
  thread_local EnvelopeScratch scratch;
  EnvelopeScratch& w = scratch;  // one thread-local lookup
  vertex_groups(ne, k, Bp, Bi, Bx, w);
  envelope_order(k, w);
  // A block whose envelope is nearly dense and large goes to SPQR, which keeps it sparse.
  if (w.panel_off.back() > kMaxPanelEntries) return false;
  assemble_normal_matrix(ne, w);
  double max_diag = 0;
  for (long i = 0; i < k; ++i) max_diag = std::max(max_diag, panel_at(w, i, i));
  auto release = [&w] {  // after a rare large block, do not hold on to its memory
    if (w.X.capacity() > kKeptPanelEntries) decltype(w.X)().swap(w.X);
  };
  if (!envelope_cholesky(k, 1e3 * rank_tolerance(ne, k, std::sqrt(max_diag)), w)) {
    release();
    return false;
  }
  auto &t = w.t, &mu = w.mu, &res = w.res;
  const auto& perm = w.perm;
  t.resize(k);
  mu.assign(k, 0.0);
  res.assign(y.data(), y.data() + ne);
  for (int pass = 0; pass < 2; ++pass) {  // solve, then one correction on the residual
    for (long i = 0; i < k; ++i) {        // t = P^T B^T res
      double s = 0;
      for (long q = Bp[perm[i]]; q < Bp[perm[i] + 1]; ++q) s += Bx[q] * res[Bi[q]];
      t[i] = s;
    }
    envelope_solve(k, w, t);
    for (long i = 0; i < k; ++i) mu[perm[i]] += t[i];
    if (pass == 1) break;
    res.assign(y.data(), y.data() + ne);
    for (long j = 0; j < k; ++j)
      for (long q = Bp[j]; q < Bp[j + 1]; ++q) res[Bi[q]] -= Bx[q] * mu[j];
  }
  release();
  out.c = Eigen::Map<const Eigen::VectorXd>(mu.data(), k);
  if (!out.c.allFinite()) return false;
  out.route = BlockQR::Route::Solved;
  out.rank = k;
  out.perm.resize(k);
  for (long j = 0; j < k; ++j) out.perm[j] = j;
  return true;
}

// mu1 = R11^-1 c and t = R11^-1 R12 lambda2 (paper eq. 21), on either route.
void block_solves(const BlockQR& f, Eigen::VectorXd& mu1, Eigen::VectorXd* lam1,
                  const Eigen::VectorXd& lam2) {
  const long r = f.rank, k = long(f.perm.size());
  mu1 = f.c;
  if (f.route == BlockQR::Route::Solved) return;
  if (f.route == BlockQR::Route::Dense) {
    const auto R11 = f.dense_r.leftCols(r).triangularView<Eigen::Upper>();
    R11.solveInPlace(mu1);
    if (lam1 && r < k) {
      Eigen::VectorXd t = f.dense_r.rightCols(k - r) * lam2;
      R11.solveInPlace(t);
      *lam1 += t;
    }
  } else {
    const Eigen::SparseMatrix<double, Eigen::ColMajor, long> R11 = f.sparse_r.leftCols(r);
    R11.triangularView<Eigen::Upper>().solveInPlace(mu1);
    if (lam1 && r < k) {
      Eigen::VectorXd t = f.sparse_r.rightCols(k - r) * lam2;
      R11.triangularView<Eigen::Upper>().solveInPlace(t);
      *lam1 += t;
    }
  }
}

}  // namespace

ProjectionAdjoint qr_backward(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                              const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z) {
  check_sizes(mass, G, lambda, grad_z);
  const auto t0 = std::chrono::steady_clock::now();
  const long n = mass.size(), m = G.rows();
  const Eigen::VectorXd inv_sqrt_m = mass.cwiseSqrt().cwiseInverse();
  const Eigen::VectorXd y = grad_z.cwiseProduct(inv_sqrt_m);

  ProjectionAdjoint out;
  out.mu.setZero(m);
  out.lambda_eff.setZero(m);
  const double lam_max = m > 0 ? lambda.cwiseAbs().maxCoeff() : 0.0;
  std::vector<long> act;
  const bool compressed = G.isCompressed();
  act.resize(size_t(m));
  long n_act = 0;
  for (long i = 0; i < m; ++i) {  // no branch: most rows of a zone are inactive, at random
    const long nz = compressed ? G.outerIndexPtr()[i + 1] - G.outerIndexPtr()[i]
                               : G.innerNonZeroPtr()[i];
    act[size_t(n_act)] = i;
    n_act += (lambda[i] > 1e-14 * lam_max) & (nz > 0);
  }
  act.resize(size_t(n_act));
  out.active = long(act.size());
  Eigen::VectorXd p = y;  // becomes (I - Q Q^T) y
  long rank = 0;
  std::vector<long> row_of(n, -1), used;
  const Blocks blocks = independent_blocks(G, act, n);
  for (size_t blk = 0; blk + 1 < blocks.start.size(); ++blk) {
    const long* const block = blocks.members.data() + blocks.start[blk];
    const long k = blocks.start[blk + 1] - blocks.start[blk];
    if (k == 1) {  // one column b: R = |b|, mu = b^T y / |b|^2
      const long i = act[block[0]];
      double bb = 0, by = 0;
      long ne = 0;
      for (SparseRowMatrix::InnerIterator it(G, i); it; ++it, ++ne) {
        const double b = it.value() * inv_sqrt_m[it.col()];
        bb += b * b;
        by += b * y[it.col()];
      }
      if (std::sqrt(bb) <= rank_tolerance(ne, 1, std::sqrt(bb))) continue;
      const double mu = by / bb;
      for (SparseRowMatrix::InnerIterator it(G, i); it; ++it)
        p[it.col()] -= it.value() * inv_sqrt_m[it.col()] * mu;
      out.mu[i] = mu;
      out.lambda_eff[i] = lambda[i];
      ++rank;
      continue;
    }
    // B = W^-1/2 G_A^T on the ne variables the block's constraints touch (the other rows are
    // zero); `used` maps its rows back, in increasing order so that columns stay sorted.
    used.clear();
    long nnz = 0;
    for (long j = 0; j < k; ++j)
      for (SparseRowMatrix::InnerIterator it(G, act[block[j]]); it; ++it, ++nnz)
        if (row_of[it.col()] < 0) row_of[it.col()] = 0, used.push_back(it.col());
    const long ne = long(used.size());
    if (ne * 16 >= n) {  // most of the zone: one pass over its variables beats a sort
      used.clear();
      for (long e = 0; e < n; ++e)
        if (row_of[e] == 0) used.push_back(e);
    } else {
      std::sort(used.begin(), used.end());
    }
    for (long e = 0; e < ne; ++e) row_of[used[e]] = e;

    BlockQR f;
    std::vector<long> Bp(k + 1), Bi(nnz);
    std::vector<double> Bx(nnz);
    long pos = 0;
    for (long j = 0; j < k; ++j) {
      Bp[j] = pos;
      for (SparseRowMatrix::InnerIterator it(G, act[block[j]]); it; ++it, ++pos) {
        Bi[pos] = row_of[it.col()];
        Bx[pos] = it.value() * inv_sqrt_m[it.col()];
      }
    }
    Bp[k] = pos;
    Eigen::VectorXd yb(ne);
    for (long e = 0; e < ne; ++e) yb[e] = y[used[e]];
    if (ne * k * k <= kDenseQRFlops) {
      Eigen::MatrixXd Bd = Eigen::MatrixXd::Zero(ne, k);
      for (long j = 0; j < k; ++j)
        for (long q = Bp[j]; q < Bp[j + 1]; ++q) Bd(Bi[q], j) = Bx[q];
      f = dense_block_qr(Bd, yb);
    } else if (!cholesky_block_qr(ne, k, Bp, Bi, Bx, yb, f)) {
      cholmod_common* cc = cholmod_workspace();
      cholmod_sparse* B = cholmod_l_allocate_sparse(ne, k, nnz, 1, 1, 0, CHOLMOD_REAL, cc);
      cholmod_dense* Y = cholmod_l_allocate_dense(ne, 1, ne, CHOLMOD_REAL, cc);
      if (!B || !Y) {
        cholmod_l_free_sparse(&B, cc);
        cholmod_l_free_dense(&Y, cc);
        throw std::runtime_error("qr_backward: CHOLMOD could not allocate " +
                                 std::to_string(ne) + " x " + std::to_string(k));
      }
      std::copy(Bp.begin(), Bp.end(), static_cast<SuiteSparse_long*>(B->p));
      std::copy(Bi.begin(), Bi.end(), static_cast<SuiteSparse_long*>(B->i));
      std::copy(Bx.begin(), Bx.end(), static_cast<double*>(B->x));
      std::copy(yb.data(), yb.data() + ne, static_cast<double*>(Y->x));
      try {
        f = sparse_block_qr(B, Y, cc);
      } catch (...) {
        cholmod_l_free_sparse(&B, cc);
        cholmod_l_free_dense(&Y, cc);
        throw;
      }
      cholmod_l_free_sparse(&B, cc);
      cholmod_l_free_dense(&Y, cc);
    }
    for (long e : used) row_of[e] = -1;

    const long r = f.rank;
    Eigen::VectorXd lam1(r), lam2(k - r), mu1;
    for (long j = 0; j < r; ++j) lam1[j] = lambda[act[block[f.perm[j]]]];
    for (long j = r; j < k; ++j) lam2[j - r] = lambda[act[block[f.perm[j]]]];
    block_solves(f, mu1, &lam1, lam2);
    // Projection onto range(B_1): p -= B_1 mu1.
    for (long j = 0; j < r; ++j) {
      const long col = f.perm[j];
      for (long q = Bp[col]; q < Bp[col + 1]; ++q) p[used[Bi[q]]] -= Bx[q] * mu1[j];
      out.mu[act[block[col]]] = mu1[j];
      out.lambda_eff[act[block[col]]] = lam1[j];
    }
    rank += r;
  }
  out.d_z = p.cwiseProduct(inv_sqrt_m);
  out.rank = rank;
  record_backward({BackwardKind::QR, rank, n, seconds_since(t0)});
  return out;
}

ProjectionAdjoint kkt_backward(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                               const Eigen::VectorXd& h, const Eigen::VectorXd& z,
                               const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z) {
  check_sizes(mass, G, lambda, grad_z);
  if (h.size() != G.rows() || z.size() != mass.size())
    throw std::invalid_argument("kkt_backward: expected h (m,) and z (n,)");
  const auto t0 = std::chrono::steady_clock::now();
  const long n = mass.size(), m = G.rows();
  const Eigen::MatrixXd Gd = Eigen::MatrixXd(G);
  const Eigen::VectorXd slack = Gd * z + h;
  const double lam_max = m > 0 ? lambda.cwiseAbs().maxCoeff() : 0.0;
  const double slack_scale = 1e-12 * (1 + (m > 0 ? h.cwiseAbs().maxCoeff() : 0.0));

  // K^T = [W, G^T D(lambda); -G, D(G z + h)]; a constraint with lambda = 0 and zero slack would
  // make K singular, its row is decoupled instead (its multiplier carries no gradient).
  Eigen::MatrixXd Kt = Eigen::MatrixXd::Zero(n + m, n + m);
  Kt.topLeftCorner(n, n).diagonal() = mass;
  for (long i = 0; i < m; ++i) {
    const bool active = lambda[i] > 1e-14 * lam_max;
    Kt.block(0, n + i, n, 1) = Gd.row(i).transpose() * (active ? lambda[i] : 0.0);
    Kt.block(n + i, 0, 1, n) = -Gd.row(i);
    Kt(n + i, n + i) = active ? slack[i] : (std::abs(slack[i]) > slack_scale ? slack[i] : 1.0);
  }
  Eigen::VectorXd rhs = Eigen::VectorXd::Zero(n + m);
  rhs.head(n) = grad_z;
  Eigen::PartialPivLU<Eigen::MatrixXd> lu(Kt);
  Eigen::VectorXd a = lu.solve(rhs);
  if (!a.allFinite() || (Kt * a - rhs).norm() > 1e-9 * (1 + rhs.norm()))
    a = Kt.completeOrthogonalDecomposition().solve(rhs);  // dependent active constraints

  ProjectionAdjoint out;
  out.d_z = a.head(n);
  out.mu.setZero(m);
  out.lambda_eff = lambda;
  for (long i = 0; i < m; ++i)
    if (lambda[i] > 1e-14 * lam_max) out.mu[i] = lambda[i] * a[n + i], ++out.active;
  out.rank = n + m;
  record_backward({BackwardKind::KKT, n + m, n, seconds_since(t0)});
  return out;
}

}  // namespace diffcloth::collision
