// The backward of the zones' QPs (impact_zones.h, impact_zones_backward): per zone, by QR or the
// dense KKT baseline, chained to the constraints' normals, weights and offsets.
#include <limits>
#include <stdexcept>
#include <vector>

#include "core/collision/impact_zones_internal.h"
#include "core/collision/stats.h"

namespace diffcloth::collision {

using detail::local_of;
using detail::Zone;
using detail::zone_qp;
using detail::zones_of;

ZoneGradients impact_zones_backward(const Eigen::VectorXd& vertex_mass,
                                    const std::vector<ZoneConstraint>& cons, const Positions& z,
                                    const Eigen::VectorXd& lambda, const Positions& grad_z,
                                    bool use_qr) {
  const long n = z.rows(), I = long(cons.size());
  if (lambda.size() != I || grad_z.rows() != n || vertex_mass.size() != n)
    throw std::invalid_argument(
        "impact_zones_backward: expected lambda (I,), grad_z and mass "
        "matching z (n, 3)");
  ZoneGradients out;
  out.grad_x = grad_z;  // vertices outside every zone: z = x
  out.grad_normal.setZero(I, 3);
  out.grad_weights.setZero(I, 4);
  out.grad_h.setZero(I);
  std::vector<long> zone_of;
  std::vector<Zone> zones = zones_of(cons, n, zone_of);
  // The comparison (dense KKT on the same QPs, timed and unused) runs after every zone's QR,
  // only while its records are kept.
  const bool compare = use_qr && compare_backwards() && recording();
  struct Deferred {
    SparseRowMatrix G;
    Eigen::VectorXd h, z, mass, lambda, grad;
  };
  std::vector<Deferred> deferred;
  for (const Zone& zone : zones) {
    SparseRowMatrix G;
    Eigen::VectorXd h;
    zone_qp(zone, cons, G, h);
    const long nv = long(zone.verts.size()), m = long(zone.cons.size());
    Eigen::VectorXd zz(3 * nv), mz(3 * nv), gz(3 * nv), lz(m);
    for (long a = 0; a < nv; ++a)
      for (int d = 0; d < 3; ++d) {
        zz[3 * a + d] = z(zone.verts[a], d);
        mz[3 * a + d] = vertex_mass[zone.verts[a]];
        gz[3 * a + d] = grad_z(zone.verts[a], d);
      }
    for (long r = 0; r < m; ++r) lz[r] = lambda[zone.cons[r]];
    const ProjectionAdjoint adj =
        use_qr ? qr_backward(mz, G, lz, gz) : kkt_backward(mz, G, h, zz, lz, gz);
    if (compare) deferred.push_back({G, h, zz, mz, lz, gz});
    for (long a = 0; a < nv; ++a)
      for (int d = 0; d < 3; ++d) out.grad_x(zone.verts[a], d) = mz[3 * a + d] * adj.d_z[3 * a + d];
    // dL/dG_{r, vertex k} = -mu_r z_k + lambda_eff_r d_z_k, then chain to n and w.
    for (long r = 0; r < m; ++r) {
      const long i = zone.cons[r];
      if (adj.mu[r] == 0 && adj.lambda_eff[r] == 0) continue;
      const ZoneConstraint& c = cons[i];
      out.grad_h[i] = -adj.mu[r];
      for (int k = 0; k < 4; ++k) {
        if (c.verts[k] < 0) continue;
        const long a = local_of(zone, c.verts[k]);
        const Vec3 dG =
            -adj.mu[r] * zz.segment<3>(3 * a) + adj.lambda_eff[r] * adj.d_z.segment<3>(3 * a);
        out.grad_weights(i, k) = c.normal.dot(dG);
        out.grad_normal.row(i) += c.weights[k] * dG.transpose();
      }
    }
  }
  for (const Deferred& q : deferred) {
    const long nn = q.z.size(), m = q.h.size();
    if (nn + m <= kCompareMaxSize)
      kkt_backward(q.mass, q.G, q.h, q.z, q.lambda, q.grad);
    else
      record_backward({BackwardKind::KKT, nn + m, nn, std::numeric_limits<double>::quiet_NaN()});
  }
  if (compare) pair_last_records(long(deferred.size()));
  return out;
}

}  // namespace diffcloth::collision
