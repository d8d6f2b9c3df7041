// Envelope Cholesky of the normal matrix P^T B^T B P of one block of the QR backward (see
// qr_backward.h): B (ne x k, compressed columns) is W^-1/2 G_A^T restricted to the variables
// its constraints touch, and P a column order that keeps the envelope of B^T B small.
//
// The pieces, in the order the Cholesky route calls them on one EnvelopeScratch:
//  1. vertex_groups: B by rows, and its row groups (consecutive rows with one pattern: the x,
//     y, z of a vertex).
//  2. envelope_order: P from reverse Cuthill-McKee on the graph of the groups, the envelope
//     of each row of P^T B^T B P and the panels that hold it (rows in blocks of kPanelRows,
//     each block's columns from its rows' earliest first entry).
//  3. assemble_normal_matrix: the lower triangle of P^T B^T B P into the panels.
//  4. envelope_cholesky: L L^T of the panels, in place.
//  5. envelope_solve: t <- (L L^T)^-1 t.
// Internal to the collision code; declared here so that the pieces can be tested one by one.
#pragma once

#include <Eigen/Core>
#include <cstddef>
#include <vector>

namespace diffcloth::collision {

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

// Rows of the envelope factor held together: one vector register of doubles with AVX-512.
constexpr long kPanelRows = 8;
// Panels beyond this many entries (1 GiB) are not built; the thread keeps at most 32 MiB of
// them between calls.
constexpr long kMaxPanelEntries = long(1) << 27;
constexpr size_t kKeptPanelEntries = size_t(1) << 22;

// Reverse Cuthill-McKee order of a symmetric pattern of k nodes given as adjacency lists
// (CSR: the neighbours of v are ai[ap[v]..ap[v+1]), no diagonal): breadth-first from a
// pseudo-peripheral node of each component (one George-Liu step), neighbours by increasing
// degree, then reversed. It keeps the envelope (the band under the first entry of each row)
// small. Returns perm with perm[new] = old.
std::vector<long> reverse_cuthill_mckee(long k, const std::vector<long>& ap,
                                        const std::vector<long>& ai);

// B by rows (w.rp, w.rc, w.rv) and its row groups (w.lead, w.gid, w.glead), and the groups
// each column touches (w.jgp, w.jgi). A group's rows share one pattern: the constraints on
// that vertex, and any two of them share a nonzero of B^T B.
void vertex_groups(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                   const std::vector<double>& Bx, EnvelopeScratch& w);

// After vertex_groups: an order of the columns for a small envelope of B^T B, from the group
// graph (much smaller than the graph of B^T B: a vertex per group, linked when a constraint
// touches both): reverse Cuthill-McKee on the groups, then the constraints by the last group
// they touch, ties by the first. Fills w.perm (perm[new] = old), w.inv, the envelope w.first
// (row i spans columns first[i]..i) and the panel layout (w.panel_first, w.panel_off,
// w.row_base; the panels need w.panel_off.back() entries).
void envelope_order(long k, EnvelopeScratch& w);

// Element (i, c) of the panels (c >= first[i]).
inline double& panel_at(EnvelopeScratch& w, long i, long c) {
  return w.X[size_t(w.row_base[i] + c * kPanelRows)];
}

// After envelope_order: the lower triangle of P^T B^T B P into the panels w.X (zero outside),
// a group at a time: the group's rows contribute B(e, a) B(e, b) to every pair of its
// constraints.
void assemble_normal_matrix(long ne, EnvelopeScratch& w);

// Cholesky factor L L^T of the envelope matrix in the panels, in place: the current block's
// rows against the rows of each earlier block it reaches are an 8 x 8 product over their
// common columns then a triangular solve with that block's diagonal, all in whole vectors.
// The diagonal blocks end lower triangular (upper part zero); w.inv_diag holds 1 / L(i, i).
// False if a pivot is not positive or its square root does not clear `tol`.
bool envelope_cholesky(long k, double tol, EnvelopeScratch& w);

// t <- (L L^T)^-1 t with the panel factor (t in the permuted order, k entries).
void envelope_solve(long k, const EnvelopeScratch& w, std::vector<double>& t);

}  // namespace diffcloth::collision
