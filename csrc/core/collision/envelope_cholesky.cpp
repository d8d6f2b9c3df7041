#include "core/collision/envelope_cholesky.h"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>

namespace diffcloth::collision {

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
    const bool same =
        e > 0 && e - lead[e - 1] < 3 && len == rp[e] - rp[e - 1] &&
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
    for (; c + 1 < I; c += 2)
      u0 += ConstVec(P + c * R) * t[c], u1 += ConstVec(P + (c + 1) * R) * t[c + 1];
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

}  // namespace diffcloth::collision
