// Wind: per-face pressure on the normal component of the air velocity relative to the face and
// tangential drag (cloth_model.h, wind_force), a third per vertex, with the normals at the
// geometry positions; explicit (ArcSim's) or integrated over the step (the default). The adjoint
// differentiates y^T dt f over the face's three geometry positions, the relative velocity, the
// air density, the drag and the face's areal density by wind_force's reverse mode, written out.
#include <cstring>
#include <vector>

#include "core/cloth_model.h"
#include "core/energies/energy.h"

namespace diffcloth {
namespace {

bool has_wind(const StepParameters& p) { return p.wind_density != 0.0 || p.wind_drag != 0.0; }

// The span over which wind_force integrates: dt, or 0 for the explicit force.
double wind_relax_time(const StepParameters& p) { return p.wind_explicit ? 0.0 : p.dt; }

V relative_velocity(const StepParameters& p, const double* v, const int64_t* vi) {
  const V vmean = (load3(v, vi[0]) + load3(v, vi[1]) + load3(v, vi[2])) * (1.0 / 3.0);
  return V(p.wind_velocity[0], p.wind_velocity[1], p.wind_velocity[2]) - vmean;
}

// The faces with air.
int64_t elements(const ClothTopology& t, const StepParameters& p) {
  return p.wind_density != 0.0 || p.wind_drag != 0.0 ? t.num_faces : 0;
}

void assemble(const AssemblyContext& ctx) {
  const ClothTopology& t = ctx.topo;
  const StepParameters& p = ctx.p;
  if (!has_wind(p)) return;
  const double dt = p.dt;
  const double relax = wind_relax_time(p);
  const double* gx = ctx.geometry;
  std::vector<V> fw(t.num_faces);
  ctx.pfor(t.num_faces, kElementGrain, [&](int64_t begin, int64_t end) {
    for (int64_t f = begin; f < end; ++f) {
      const int64_t* vi = &t.faces[3 * f];
      const V x0 = load3(gx, vi[0]), x1 = load3(gx, vi[1]), x2 = load3(gx, vi[2]);
      const V vrel = relative_velocity(p, ctx.v, vi);
      fw[f] = wind_force(x0, x1, x2, vrel, t.face_area[f], p.wind_density, p.wind_drag,
                         p.density[t.face_material[f]], relax) *
              (dt / 3.0);
    }
  });
  for (int64_t f = 0; f < t.num_faces; ++f)
    for (int a = 0; a < 3; ++a) add3(ctx.rhs, t.faces[3 * f + a], fw[f]);
}

void adjoint(const AdjointContext& ctx) {
  const ClothTopology& t = ctx.topo;
  const StepParameters& p = ctx.p;
  const StepGradients& g = ctx.g;
  if (!has_wind(p) && !g.wind_density && !g.wind_drag) return;
  const double dt = p.dt;
  const double relax = wind_relax_time(p);
  struct FaceOut {
    double gg[9], vrel[3], pd[3];
  };
  map_elements<FaceOut>(
      ctx.pfor, t.num_faces,
      [&](int64_t f, FaceOut& o) {
        const int64_t* vi = &t.faces[3 * f];
        const V ysum =
            (load3(ctx.y, vi[0]) + load3(ctx.y, vi[1]) + load3(ctx.y, vi[2])) * (dt / 3.0);
        WindGradient wg;
        wind_force_gradient(load3(ctx.geometry, vi[0]), load3(ctx.geometry, vi[1]),
                            load3(ctx.geometry, vi[2]), relative_velocity(p, ctx.v, vi),
                            t.face_area[f], p.wind_density, p.wind_drag,
                            p.density[t.face_material[f]], relax, ysum, &wg);
        std::memcpy(o.gg, wg.x, sizeof o.gg);
        std::memcpy(o.vrel, wg.vrel, sizeof o.vrel);
        o.pd[0] = wg.rho, o.pd[1] = wg.drag, o.pd[2] = wg.sigma;
      },
      [&](int64_t f, const FaceOut& o) {
        const int64_t* vi = &t.faces[3 * f];
        add_to_vertices<3>(ctx.g_geometry, vi, o.gg);
        if (g.v)  // v_rel = wind - mean of v
          for (int a = 0; a < 3; ++a)
            for (int q = 0; q < 3; ++q) g.v[3 * vi[a] + q] -= o.vrel[q] / 3.0;
        if (g.wind_velocity)
          for (int q = 0; q < 3; ++q) g.wind_velocity[q] += o.vrel[q];
        if (g.wind_density) *g.wind_density += o.pd[0];
        if (g.wind_drag) *g.wind_drag += o.pd[1];
        if (g.density) g.density[t.face_material[f]] += o.pd[2];
      });
}

}  // namespace

const Energy wind_energy{"wind", elements, assemble, adjoint};

}  // namespace diffcloth
