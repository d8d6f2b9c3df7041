// The backward's closed forms in core/cloth_model.h against dual numbers over every input:
// wind_force_gradient (wind_force's reverse mode) against Dual<15>, and the dihedral angle's
// Hessian products of dihedral_hessian_products against the Jacobian of its gradient by Dual<12>.
#include <gtest/gtest.h>

#include <cmath>

#include "core/cloth_model.h"
#include "test_helpers.h"

namespace diffcloth {
namespace {

using V = V3<double>;
using test::Random;

V random_vec(Random& r, double scale = 1.0) {
  return V(scale * r.normal(), scale * r.normal(), scale * r.normal());
}

// The largest |a - b| over the largest |b| (and 1e-300).
struct Worst {
  double diff = 0.0, size = 0.0;
  void add(double a, double b) {
    diff = std::max(diff, std::fabs(a - b));
    size = std::max(size, std::fabs(b));
  }
  double relative() const { return diff / std::max(size, 1e-300); }
};

TEST(WindForceGradient, MatchesDualNumbersOverAllFifteenInputs) {
  Random r(11);
  using D = Dual<15>;
  int negative = 0, positive = 0;
  for (int trial = 0; trial < 400; ++trial) {
    const V x[3] = {random_vec(r), random_vec(r), random_vec(r)};
    const V vrel = random_vec(r, 3.0), Y = random_vec(r);
    const double area = r.uniform(0.01, 1.0), rho = r.uniform(0.1, 2.0);
    const double drag = trial % 3 == 0 ? 0.0 : r.uniform(0.0, 1.0);
    const double sigma = r.uniform(0.05, 0.5);
    const double dt = trial % 2 == 0 ? 0.0 : r.uniform(1e-3, 0.05);
    V3<D> xd[3];
    for (int a = 0; a < 3; ++a)
      xd[a] = V3<D>(D::variable(x[a].x, 3 * a), D::variable(x[a].y, 3 * a + 1),
                    D::variable(x[a].z, 3 * a + 2));
    const V3<D> vd(D::variable(vrel.x, 9), D::variable(vrel.y, 10), D::variable(vrel.z, 11));
    const V3<D> f = wind_force(xd[0], xd[1], xd[2], vd, area, D::variable(rho, 12),
                               D::variable(drag, 13), D::variable(sigma, 14), dt);
    const D s = dotc(f, Y);
    WindGradient g;
    wind_force_gradient(x[0], x[1], x[2], vrel, area, rho, drag, sigma, dt, Y, &g);
    const double mine[15] = {g.x[0],    g.x[1],    g.x[2], g.x[3], g.x[4],
                             g.x[5],    g.x[6],    g.x[7], g.x[8], g.vrel[0],
                             g.vrel[1], g.vrel[2], g.rho,  g.drag, g.sigma};
    Worst w;
    for (int k = 0; k < 15; ++k) w.add(mine[k], s.d[k]);
    EXPECT_LT(w.relative(), 1e-13) << "trial " << trial << " dt " << dt;
    const V n = cross(x[1] - x[0], x[2] - x[0]);
    (dot(n, vrel) < 0.0 ? negative : positive)++;
  }
  EXPECT_GT(negative, 100);  // both sides of the face met the wind
  EXPECT_GT(positive, 100);
}

TEST(WindForceGradient, CollapsedTriangleHasNoGradient) {
  WindGradient g;
  const V a(0.0, 0.0, 0.0), b(1.0, 0.0, 0.0), c(2.0, 0.0, 0.0);
  wind_force_gradient(a, b, c, V(0.0, 3.0, 0.0), 0.5, 1.0, 0.2, 0.1, 0.01, V(1.0, 1.0, 1.0), &g);
  for (double d : g.x) EXPECT_EQ(d, 0.0);
  for (double d : g.vrel) EXPECT_EQ(d, 0.0);
  EXPECT_EQ(g.rho, 0.0);
  EXPECT_EQ(g.drag, 0.0);
  EXPECT_EQ(g.sigma, 0.0);
}

TEST(DihedralHessianProducts, MatchTheGradientsJacobianByDualNumbers) {
  Random r(7);
  using D = Dual<12>;
  for (int trial = 0; trial < 400; ++trial) {
    V xs[4], ys[4], ws[4];
    for (int a = 0; a < 4; ++a) xs[a] = random_vec(r), ys[a] = random_vec(r), ws[a] = random_vec(r);
    V3<D> xd[4], gd[4];
    for (int a = 0; a < 4; ++a)
      xd[a] = V3<D>(D::variable(xs[a].x, 3 * a), D::variable(xs[a].y, 3 * a + 1),
                    D::variable(xs[a].z, 3 * a + 2));
    const double theta_dual = value(dihedral_angle(xd[0], xd[1], xd[2], xd[3], gd));
    V g[4], Hy[4], Hw[4];
    const double theta = dihedral_hessian_products(xs, ys, ws, g, Hy, Hw);
    EXPECT_EQ(theta, theta_dual);
    // (J^T y)_k = sum_b dg_b/dx_k . y_b: equal to H y where J, the gradient's Jacobian, is the
    // Hessian (symmetric).
    Worst wy, ww, wg;
    for (int k = 0; k < 12; ++k) {
      double jy = 0.0, jw = 0.0;
      for (int b = 0; b < 4; ++b) {
        jy += gd[b].x.d[k] * ys[b].x + gd[b].y.d[k] * ys[b].y + gd[b].z.d[k] * ys[b].z;
        jw += gd[b].x.d[k] * ws[b].x + gd[b].y.d[k] * ws[b].y + gd[b].z.d[k] * ws[b].z;
      }
      wy.add((&Hy[k / 3].x)[k % 3], jy);
      ww.add((&Hw[k / 3].x)[k % 3], jw);
      wg.add((&g[k / 3].x)[k % 3], value((&gd[k / 3].x)[k % 3]));
    }
    EXPECT_LT(wy.relative(), 1e-10) << "trial " << trial;
    EXPECT_LT(ww.relative(), 1e-10) << "trial " << trial;
    EXPECT_EQ(wg.diff, 0.0);
  }
}

TEST(DihedralHessianProducts, ZeroOnACollapsedHinge) {
  const V xs[4] = {V(0.0, 0.0, 0.0), V(0.0, 0.0, 0.0), V(1.0, 0.0, 0.0), V(0.0, 1.0, 0.0)};
  const V ys[4] = {V(1.0, 2.0, 3.0), V(1.0, 0.0, 0.0), V(0.0, 1.0, 0.0), V(0.0, 0.0, 1.0)};
  V g[4], Hy[4], Hw[4];
  EXPECT_EQ(dihedral_hessian_products(xs, ys, ys, g, Hy, Hw), 0.0);
  for (int a = 0; a < 4; ++a) {
    EXPECT_EQ(dot(g[a], g[a]), 0.0);
    EXPECT_EQ(dot(Hy[a], Hy[a]), 0.0);
    EXPECT_EQ(dot(Hw[a], Hw[a]), 0.0);
  }
}

}  // namespace
}  // namespace diffcloth
