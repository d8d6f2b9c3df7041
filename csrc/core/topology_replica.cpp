#include "core/topology_replica.h"

#include <stdexcept>

namespace diffcloth {

std::shared_ptr<ClothTopology> replicate_topology(const ClothTopology& t) {
  if (!t.system.pattern || !t.system.solver)
    throw std::invalid_argument("replicate_topology: the topology is not finalized");
  auto r = std::make_shared<ClothTopology>();
  r->num_vertices = t.num_vertices, r->num_faces = t.num_faces, r->num_hinges = t.num_hinges;
  r->faces = t.faces, r->face_material = t.face_material;
  r->face_du = t.face_du, r->face_dv = t.face_dv, r->face_area = t.face_area;
  r->hinges = t.hinges, r->hinge_material = t.hinge_material;
  r->hinge_coeff = t.hinge_coeff, r->hinge_kappa = t.hinge_kappa;
  r->hinge_bias = t.hinge_bias, r->hinge_theta0 = t.hinge_theta0;
  r->system.pattern = std::make_unique<BlockPattern>(*t.system.pattern);
  r->system.face_block = t.system.face_block;
  r->system.hinge_block = t.system.hinge_block;
  r->system.diag_block = t.system.diag_block;
  r->system.solver = t.system.solver->replica();
  r->system.id = t.system.id;
  r->recent_factors = t.recent_factors;  // each scene's own, whichever copy steps it
  return r;
}

}  // namespace diffcloth
