// The inputs of the implicit step, declared once (torch-free). Generated from these two tables:
// the fields of StepParameters and StepGradients (core/implicit_step.h) and, in csrc/ops, the
// op schemas, the kernels' parameter lists, the argument checks and conversions, the gradient
// outputs and the list that Python reads (implicit_step_inputs).
//
// Tensor inputs: X(name, diff, kind, ctype, shape, check, doc)
//   diff   1: differentiable (a gradient output of the backward, a StepGradients field)
//   kind   State: x and v, passed to the core functions on their own
//          Topology: static mesh data, held by the cached ClothTopology
//          Array: a StepParameters field `const ctype* name` (null when the tensor is empty)
//          Value: a 0-dim tensor, a StepParameters field `ctype name`
//   ctype  double (float64 tensor) or int64_t (int64 tensor)
//   shape  comma-separated sizes: a number is fixed; a letter is a size named by the first
//          input that has it (n vertices, F faces, H hinges, M materials, K handle nodes,
//          P proximity constraints, O obstacle vertices); "n?" also allows 0; "" is 0-dim
//   doc    shape and units. geometry_x: the positions of the wind normals and of the bending
//          table's angle (ArcSim's lagging world-space data), (0, 3) for x itself; hinges: edge
//          x0 x1, x2 opposite in face A, x3 in face B; hinge_data: l^2 / (4 (aA + aB)),
//          l / (10 (aA + aB)), direction bias, rest angle; proximity_verts: VF (p, a, b, c) or
//          EE (p0, p1, q0, q1), see core/proximity.h, indices n + j for obstacle vertex j;
//          obstacle_friction: the coefficient of pairs with an obstacle vertex
//   check  of every value: Any, Finite, Positive (finite > 0), NonNegative (finite >= 0),
//          Vertex (index in [0, n)), Node (index in [0, n + O)), Material (index in [0, M)),
//          Kind (a ProximityKind: 0 VF, 1 EE, 2 PT, 3 SS; core/proximity.h)
#pragma once

#define DC_STEP_TENSORS(X)                                                                   \
  X(x, 1, State, double, "n,3", Finite, "(n, 3) positions, m")                               \
  X(v, 1, State, double, "n,3", Finite, "(n, 3) velocities, m/s")                            \
  X(geometry_x, 1, Array, double, "n?,3", Finite, "(n, 3) or (0, 3): x itself, m")           \
  X(faces, 0, Topology, int64_t, "F,3", Vertex, "(F, 3)")                                    \
  X(face_material, 0, Topology, int64_t, "F", Material, "(F,)")                              \
  X(dm_inv, 0, Topology, double, "F,2,2", Finite, "(F, 2, 2) inverse rest matrices")         \
  X(face_area, 0, Topology, double, "F", Finite, "(F,) rest areas, m^2")                     \
  X(hinges, 0, Topology, int64_t, "H,4", Vertex, "(H, 4) edge x0 x1, x2 in A, x3 in B")      \
  X(hinge_material, 0, Topology, int64_t, "H,2", Material, "(H, 2)")                         \
  X(hinge_data, 0, Topology, double, "H,4", Finite, "(H, 4) l^2/4A, l/10A, bias, angle")     \
  X(density, 1, Array, double, "M", Positive, "(M,) kg/m^2")                                 \
  X(stretching, 1, Array, double, "M,6,4", Finite, "(M, 6, 4) N/m")                          \
  X(bending, 1, Array, double, "M,3,5", Finite, "(M, 3, 5) N m")                             \
  X(damping, 1, Array, double, "M", NonNegative, "(M,) s")                                   \
  X(gravity, 1, Array, double, "3", Finite, "(3,) m/s^2")                                    \
  X(wind_velocity, 1, Array, double, "3", Finite, "(3,) m/s")                                \
  X(wind_density, 1, Value, double, "", NonNegative, "() kg/m^3")                            \
  X(wind_drag, 1, Value, double, "", NonNegative, "()")                                      \
  X(external_force, 1, Array, double, "n,3", Finite, "(n, 3) N")                             \
  X(handle_nodes, 0, Array, int64_t, "K", Vertex, "(K,)")                                    \
  X(handle_targets, 1, Array, double, "K,3", Finite, "(K, 3) m")                             \
  X(handle_stiffness, 1, Value, double, "", NonNegative, "() N/m")                           \
  X(obstacle_x, 1, Array, double, "O,3", Finite, "(O, 3) obstacle vertices at the start, m") \
  X(obstacle_v, 1, Array, double, "O,3", Finite, "(O, 3) obstacle vertex velocities, m/s")   \
  X(proximity_verts, 0, Array, int64_t, "P,4", Node, "(P, 4) VF p a b c, EE p0 p1 q0 q1")    \
  X(proximity_kind, 0, Array, int64_t, "P", Kind, "(P,) 0 VF, 1 EE, 2 PT, 3 SS")             \
  X(proximity_stiffness, 0, Array, double, "P", NonNegative, "(P,) stiffness * area, N/m")   \
  X(friction, 1, Value, double, "", NonNegative, "() Coulomb coefficient, cloth-cloth")      \
  X(obstacle_friction, 1, Value, double, "", NonNegative, "() Coulomb, cloth-obstacle")

// Scalar inputs: X(name, ctype, schema type, kind, check, doc); kind Param: a StepParameters
// field, Op: read by the op only. Checks as above.
#define DC_STEP_SCALARS(X)                                                                    \
  X(dt, double, "float", Param, Positive, "s")                                                \
  X(topology_key, int64_t, "int", Op, Any, "key of the cached ClothTopology")                 \
  X(model_flags, int64_t, "int", Op, Any, "bits of DC_MODEL_FLAGS")                           \
  X(repulsion_thickness, double, "float", Param, Any, "r, m (> 0 with proximity pairs)")      \
  X(repulsion_linear_depth, double, "float", Param, NonNegative,                              \
    "h, m: the implicit contact's penalty force grows linearly beyond depth h (0: never)")    \
  X(projection_thickness, double, "float", Param, NonNegative, "m")                           \
  X(friction_cap, double, "float", Param, Positive, "K: |f|/|v_t| <= K / (dt sum w^2/m)")     \
  X(newton_iterations, int64_t, "int", Param, Positive, "most iterations of the step (>= 1)") \
  X(newton_tol, double, "float", Param, NonNegative, "relative residual to stop at")

// The model's options, the bits of model_flags, declared once: X(name, bit, doc). Each is a
// bool field `name` of StepParameters, set from its bit by the op; Python reads the table as
// the IntFlag diffcloth.ops.ModelFlag (ModelOptions.flags builds the bits).
#define DC_MODEL_FLAGS(X)                                                                    \
  X(stretching_grid, 1, "ArcSim's 30^3 cache of the stretching stiffness, read trilinearly") \
  X(bending_signed, 2, "the bending table read at the signed angle (the paper's code)")      \
  X(no_handle_velocity, 4, "b without the handles' dt^2 J v (the reference's formula)")      \
  X(proximity_absolute, 8, "ArcSim's absolute 1e-6 m^4 threshold of degenerate pairs")       \
  X(wind_explicit, 16, "ArcSim's explicit wind force, not integrated over the step")         \
  X(backward_no_jacobian_derivative, 32,                                                     \
    "the approximate backward: the derivative of the force Jacobian left out")               \
  X(contact_implicit, 64,                                                                    \
    "the proximity repulsion and friction at the end of the step, solved to convergence")    \
  X(linear_solver_reuse, 128,                                                                \
    "the step's systems solved by conjugate gradients preconditioned with a recent factor")

namespace diffcloth {

enum class InputCheck { Any, Finite, Positive, NonNegative, Vertex, Node, Material, Kind };

}  // namespace diffcloth

// StepParameters fields.
#define DC_FIELD_State(ctype, name)
#define DC_FIELD_Topology(ctype, name)
#define DC_FIELD_Array(ctype, name) const ctype* name = nullptr;
#define DC_FIELD_Value(ctype, name) ctype name = 0;
#define DC_FIELD_Param(ctype, name) ctype name = 0;
#define DC_FIELD_Op(ctype, name)
#define DC_PARAMETER_FIELD(name, diff, kind, ctype, shape, check, doc) DC_FIELD_##kind(ctype, name)
#define DC_SCALAR_FIELD(name, ctype, stype, kind, check, doc) DC_FIELD_##kind(ctype, name)

// StepGradients fields.
#define DC_GRADIENT_FIELD_0(name)
#define DC_GRADIENT_FIELD_1(name) double* name = nullptr;
#define DC_GRADIENT_FIELD(name, diff, kind, ctype, shape, check, doc) DC_GRADIENT_FIELD_##diff(name)
