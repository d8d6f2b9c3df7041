// Backward of the projection QP  z = argmin 1/2 |z - x|_W^2  s.t.  G z + h >= 0.
//
// Both routes return the adjoint pair (d_z, mu) with W d_z + G^T mu = g and G_A d_z = 0, from
// which dL/dx = W d_z, dL/dh = -mu, dL/dG = -mu z^T + lambda_eff d_z^T (Liang, Lin, Koltun 2019,
// sec. 3.3-3.4).
//  * qr_backward: QR of the n x k matrix W^-1/2 G_A^T (active = lambda > 0), block by block
//    (constraints linked by shared variables): closed form for one constraint, dense
//    column-pivoted Householder for small blocks, a Cholesky QR (R^T R = B^T B, blocked
//    envelope Cholesky, corrected semi-normal equations) for large blocks of full rank, SPQR
//    for the rest, with the same rank tolerance (the routes: block_qr.h). When G_A
//    is rank deficient (rank r < k) the rank-revealing column order keeps r independent
//    constraints and moves the multipliers of the rest onto them (paper eq. 21), so lambda_eff
//    may differ from lambda there; the dropped constraints get mu = lambda_eff = 0.
//  * kkt_backward: the dense (n + m) KKT adjoint solve over all constraints (OptNet style).
// Each call adds a record (stats.h) while recording is on.
#pragma once

#include "core/collision/qp.h"

namespace diffcloth::collision {

struct ProjectionAdjoint {
  Eigen::VectorXd d_z;         // (n,)
  Eigen::VectorXd mu;          // (m,)
  Eigen::VectorXd lambda_eff;  // (m,) multipliers used in dL/dG
  long active = 0;             // k, constraints with lambda > 0
  long rank = 0;               // r, rank of G_A (QR route) or n + m (KKT route, system size)
};

ProjectionAdjoint qr_backward(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                              const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z);

ProjectionAdjoint kkt_backward(const Eigen::VectorXd& mass, const SparseRowMatrix& G,
                               const Eigen::VectorXd& h, const Eigen::VectorXd& z,
                               const Eigen::VectorXd& lambda, const Eigen::VectorXd& grad_z);

}  // namespace diffcloth::collision
