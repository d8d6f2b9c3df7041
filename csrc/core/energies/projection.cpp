// ArcSim's project_outside and its adjoint (see projection.h).
#include "core/energies/projection.h"

#include "core/energies/proximity_term.h"

namespace diffcloth {

void projection_pieces(const StepParameters& p, int64_t n, const double* x, const double* mass,
                       std::vector<ProjectionPiece>* pieces, std::vector<double>* wsum,
                       std::vector<double>* num) {
  wsum->assign(n, 0.0);
  num->assign(3 * n, 0.0);
  pieces->clear();
  for (int64_t c = 0; c < p.num_proximity; ++c) {
    const ProximityTerm term = proximity_term(p, x, c);
    const double d = term.geo.d - p.projection_thickness;
    if (!term.geo.ok || !(d < 0)) continue;
    const int64_t* vi = p.proximity_verts + 4 * c;
    double im = 0;
    for (int a = 0; a < 4; ++a) im += term.geo.w[a] * term.geo.w[a] * inv_mass(p, mass, vi[a]);
    ProjectionPiece pc;
    pc.c = c;
    for (int a = 0; a < 4; ++a) {
      if (!is_free(p, vi[a])) continue;  // an obstacle vertex does not move
      pc.dx[a] = term.geo.n * (-(term.geo.w[a] / mass[vi[a]]) / im * d);
      const double wn = dot(pc.dx[a], pc.dx[a]);
      (*wsum)[vi[a]] += wn;
      add3(num->data(), vi[a], pc.dx[a] * wn);
    }
    pieces->push_back(pc);
  }
}

void projection(const StepParameters& p, int64_t n, const double* x, const double* mass,
                double* delta) {
  if (p.num_proximity == 0) return;
  std::vector<ProjectionPiece> pieces;
  std::vector<double> wsum, num;
  projection_pieces(p, n, x, mass, &pieces, &wsum, &num);
  if (pieces.empty()) return;
  for (int64_t i = 0; i < n; ++i)
    if (wsum[i] > 0)
      for (int q = 0; q < 3; ++q) delta[3 * i + q] += num[3 * i + q] / wsum[i];
}

// x' = x + P(x), P_i = sum_c |dx_ci|^2 dx_ci / sum_c |dx_ci|^2.
void projection_adjoint(const AdjointContext& ctx, const double* grad_x_new) {
  const StepParameters& p = ctx.p;
  const StepGradients& g = ctx.g;
  const int64_t n = ctx.topo.num_vertices;
  const double* mass = ctx.mass;
  if (p.num_proximity == 0 || !(g.x || g.density || g.obstacle_x)) return;
  std::vector<ProjectionPiece> pieces;
  std::vector<double> wsum, num;
  projection_pieces(p, n, ctx.x, mass, &pieces, &wsum, &num);
  for (const ProjectionPiece& pc : pieces) {
    const int64_t* vi = p.proximity_verts + 4 * pc.c;
    // q_a = dL/d(dx_a) through the weighted average at vertex vi[a].
    V q[4];
    for (int a = 0; a < 4; ++a) {
      if (!is_free(p, vi[a])) continue;
      const double W = wsum[vi[a]];
      if (!(W > 0)) continue;
      const V gi = load3(grad_x_new, vi[a]), dx = pc.dx[a];
      const V avg = load3(num.data(), vi[a]) * (1.0 / W);
      q[a] = (gi * dot(dx, dx) + dx * (2 * dot(dx, gi)) - dx * (2 * dot(gi, avg))) * (1.0 / W);
    }
    using D = Dual<12>;
    V3<D> X[4];
    load_nodes_dual<12>(p, ctx.x, false, vi, 0, X);
    const ProximityGeometry<D> geo = proximity_geometry(
        static_cast<ProximityKind>(p.proximity_kind[pc.c]), X, p.proximity_absolute);
    const D d = geo.d - p.projection_thickness;
    D invm(0.0);
    double im[4];  // 1 / mass, 0 for an obstacle vertex
    for (int a = 0; a < 4; ++a) im[a] = inv_mass(p, mass, vi[a]);
    for (int a = 0; a < 4; ++a) invm += geo.w[a] * geo.w[a] * im[a];
    D s(0.0);
    for (int a = 0; a < 4; ++a)
      if (im[a] > 0) s += dotc(geo.n, q[a]) * (-(geo.w[a] * im[a]) / invm * d);
    add_node_grads<12>(p, g.x, g.obstacle_x, vi, 0, s);
    // Through the masses: dx_a = -n d w_a / (m_a invm), invm = sum_b w_b^2 / m_b.
    double wv[4], invm_v = 0;
    for (int a = 0; a < 4; ++a) wv[a] = geo.w[a].v, invm_v += wv[a] * wv[a] * im[a];
    for (int a = 0; a < 4; ++a) {
      if (!(im[a] > 0)) continue;
      const double nq = dot(values(geo.n), q[a]) * (-d.v) * wv[a];
      ctx.g_mass[vi[a]] += nq * (-im[a] * im[a] / invm_v);
      for (int b2 = 0; b2 < 4; ++b2)
        if (im[b2] > 0)
          ctx.g_mass[vi[b2]] +=
              nq * im[a] * (wv[b2] * wv[b2] * im[b2] * im[b2]) / (invm_v * invm_v);
    }
  }
}

}  // namespace diffcloth
