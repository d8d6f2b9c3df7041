// The inputs of the implicit step, declared once. The schemas of implicit_step,
// implicit_step_backward and implicit_step_profile, the kernels' parameter lists, the argument
// struct and the list that Python reads (implicit_step_inputs) are all generated from these
// two lists; adding an input is a line here, its checks in step_ops.cpp and its use in core.
//
// Tensor inputs: X(name, differentiable, description). Shapes: n vertices, F faces, H hinges,
// M materials, K handle nodes, P proximity constraints.
#define DC_STEP_TENSORS(X)                                                                     \
  X(x, 1, "(n, 3) positions, m")                                                              \
  X(v, 1, "(n, 3) velocities, m/s")                                                           \
  X(geometry_x, 1, "(n, 3) positions of the wind normals and the bending table's angle, or "  \
                   "(0, 3) for x itself")                                                     \
  X(faces, 0, "(F, 3) int64")                                                                 \
  X(face_material, 0, "(F,) int64")                                                           \
  X(dm_inv, 0, "(F, 2, 2) inverse rest matrices")                                             \
  X(face_area, 0, "(F,) rest areas, m^2")                                                     \
  X(hinges, 0, "(H, 4) int64: edge x0 x1, opposite x2 (face A), x3 (face B)")                 \
  X(hinge_material, 0, "(H, 2) int64")                                                        \
  X(hinge_data, 0, "(H, 4): l^2/(4A), l/(10A), direction bias, rest angle")                   \
  X(density, 1, "(M,) kg/m^2")                                                                \
  X(stretching, 1, "(M, 6, 4) N/m")                                                           \
  X(bending, 1, "(M, 3, 5) N m")                                                              \
  X(damping, 1, "(M,) s")                                                                     \
  X(gravity, 1, "(3,) m/s^2")                                                                 \
  X(wind_velocity, 1, "(3,) m/s")                                                             \
  X(wind_density, 1, "() kg/m^3")                                                             \
  X(wind_drag, 1, "()")                                                                       \
  X(external_force, 1, "(n, 3) N")                                                            \
  X(handle_nodes, 0, "(K,) int64")                                                            \
  X(handle_targets, 1, "(K, 3) m")                                                            \
  X(handle_stiffness, 1, "() N/m")                                                            \
  X(proximity_verts, 0, "(P, 4) int64: VF (p, a, b, c) or EE (p0, p1, q0, q1)")              \
  X(proximity_kind, 0, "(P,) int64: 0 VF, 1 EE")                                              \
  X(proximity_stiffness, 0, "(P,) collision_stiffness * area, N/m")

// Scalar inputs: X(name, C++ type, schema type).
#define DC_STEP_SCALARS(X)                  \
  X(dt, double, "float")                    \
  X(topology_key, int64_t, "int")           \
  X(model_flags, int64_t, "int")            \
  X(repulsion_thickness, double, "float")   \
  X(projection_thickness, double, "float")  \
  X(friction, double, "float")

// Bits of model_flags.
#define DC_FLAG_STRETCHING_GRID 1
#define DC_FLAG_BENDING_SIGNED 2
#define DC_FLAG_NO_HANDLE_VELOCITY 4  // b without the handles' dt^2 J v (REFERENCE's formula)

// Schema text of the inputs: "Tensor x, Tensor v, ..., float dt, int topology_key, ...".
#define DC_SCHEMA_TENSOR(name, diff, doc) "Tensor " #name ", "
#define DC_SCHEMA_SCALAR(name, ctype, stype) stype " " #name ", "
#define DC_STEP_SCHEMA DC_STEP_TENSORS(DC_SCHEMA_TENSOR) DC_STEP_SCALARS(DC_SCHEMA_SCALAR)

// Kernel parameter lists.
#define DC_PARAM_TENSOR(name, diff, doc) const at::Tensor &name,
#define DC_PARAM_SCALAR(name, ctype, stype) ctype name,
#define DC_STEP_PARAMS DC_STEP_TENSORS(DC_PARAM_TENSOR) DC_STEP_SCALARS(DC_PARAM_SCALAR)
