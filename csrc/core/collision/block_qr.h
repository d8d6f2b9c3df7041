// Factorizations of the blocks of the QR backward (see qr_backward.h). The active
// constraints split into independent blocks (no shared variable); each block's matrix
// B = W^-1/2 G_A^T, restricted to the ne variables its k constraints touch and stored by
// compressed columns (Bp, Bi, Bx), is factored by one of three routes:
//  * dense_block_qr: column-pivoted Householder QR (small blocks; reveals rank);
//  * cholesky_block_qr: Cholesky QR by the envelope Cholesky of B^T B (large blocks of full
//    rank, far from rank deficiency);
//  * sparse_block_qr: SPQR (the rest; reveals rank with the same tolerance).
// factor_block picks the route; block_solves turns a factor into the block's multipliers.
#pragma once

#include <Eigen/Dense>
#include <Eigen/Sparse>
#include <vector>

#include "core/collision/qp.h"

namespace diffcloth::collision {

// The columns of B = W^-1/2 G_A^T that share no row with the others form a diagonal block of
// B (after permutation), and the QR of B is the QR of each block: the active constraints split
// into groups linked by common variables. Block b is members[start[b]..start[b+1]) (positions
// in act, increasing).
struct Blocks {
  std::vector<long> members, start;
};

// The blocks of the constraints `act` (rows of G; G has n columns).
Blocks independent_blocks(const SparseRowMatrix& G, const std::vector<long>& act, long n);

// One block's factorization B P = Q [R11 R12; 0 0] (R11 r x r), as the pieces the adjoint
// needs: the column order P, c = (Q^T y)[0:r] and R = [R11 R12].
struct BlockQR {
  long rank = 0;
  std::vector<long> perm;   // block column order, leading `rank` independent
  Eigen::VectorXd c;        // (rank,)
  Eigen::MatrixXd dense_r;  // dense route: rank x k
  Eigen::SparseMatrix<double, Eigen::ColMajor, long> sparse_r;      // sparse route: rank x k
  enum class Route { Dense, Sparse, Solved } route = Route::Dense;  // Solved: c = mu1, rank = k
};

// Up to this many flops (ne k^2) a block goes to the dense column-pivoted Householder QR, which
// reveals rank by itself; larger ones take the Cholesky route (SPQR when that fails).
constexpr long kDenseQRFlops = 24000;

// SPQR's default rank tolerance, 20 (ne + k) eps max column norm, used by every route.
double rank_tolerance(long ne, long k, double max_col_norm);

// Column-pivoted Householder QR of the dense block B (ne x k) with right-hand side y (ne,).
BlockQR dense_block_qr(const Eigen::MatrixXd& B, const Eigen::VectorXd& y);

// SPQR of the block; throws std::runtime_error if CHOLMOD cannot allocate it or SPQR fails.
BlockQR sparse_block_qr(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                        const std::vector<double>& Bx, const Eigen::VectorXd& y);

// Cholesky QR of a block B (ne x k, CSC): R^T R = P^T B^T B P, factored as a dense envelope
// Cholesky in an order from B's vertex groups, so R is B's QR factor up to the signs of its
// rows, and mu1 = R^-1 Q^T y solves the semi-normal equations B^T B mu1 = B^T y, with one
// correction step (corrected semi-normal equations: as accurate as the Householder route while
// cond(B) is far below 1/sqrt(eps)). It cannot reveal rank, so it returns false (and the caller
// takes SPQR) unless every pivot is positive and every |R_jj| clears SPQR's rank tolerance by
// a wide margin; then out.c = mu1 in the block's column order.
bool cholesky_block_qr(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                       const std::vector<double>& Bx, const Eigen::VectorXd& y, BlockQR& out);

// The factor of one block by the route for its size: dense Householder up to kDenseQRFlops
// (ne k^2), else the Cholesky route, else SPQR.
BlockQR factor_block(long ne, long k, const std::vector<long>& Bp, const std::vector<long>& Bi,
                     const std::vector<double>& Bx, const Eigen::VectorXd& y);

// mu1 = R11^-1 c and, when lam1 is given and the block is rank deficient, lam1 += R11^-1 R12
// lam2 (paper eq. 21: the multipliers of the dependent constraints moved onto the others).
void block_solves(const BlockQR& f, Eigen::VectorXd& mu1, Eigen::VectorXd* lam1,
                  const Eigen::VectorXd& lam2);

}  // namespace diffcloth::collision
