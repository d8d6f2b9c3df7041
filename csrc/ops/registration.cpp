// Every schema of the diffcloth operator library. Kernels are registered next to their code;
// autograd formulas are registered from Python (diffcloth/ops.py).
#include <torch/library.h>

TORCH_LIBRARY(diffcloth, m) {
  // One implicit Euler step. Shapes: x, v (n,3); faces (F,3) int64; face_material (F,) int64;
  // dm_inv (F,2,2); face_area (F,); hinges (H,4) int64; hinge_material (H,2) int64;
  // hinge_data (H,4) = (l^2/(4A), l/(10A), bias, theta0); density (M,); stretching (M,6,4);
  // bending (M,3,5); damping (M,); gravity (3,); wind_velocity (3,); wind_density, wind_drag,
  // handle_stiffness (); external_force (n,3); handle_nodes (K,) int64; handle_targets (K,3).
  // Returns x', v' (n,3) and the id of the factor kept for the backward (-1 if none).
  m.def(
      "implicit_step(Tensor x, Tensor v, Tensor faces, Tensor face_material, Tensor dm_inv, "
      "Tensor face_area, Tensor hinges, Tensor hinge_material, Tensor hinge_data, "
      "Tensor density, Tensor stretching, Tensor bending, Tensor damping, Tensor gravity, "
      "Tensor wind_velocity, Tensor wind_density, Tensor wind_drag, Tensor external_force, "
      "Tensor handle_nodes, Tensor handle_targets, Tensor handle_stiffness, float dt, "
      "int topology_key, bool keep_factor) -> (Tensor, Tensor, Tensor)");
  // Backward of implicit_step. output_mask selects, in order: x, v, density, stretching,
  // bending, damping, gravity, wind_velocity, wind_density, wind_drag, external_force,
  // handle_targets, handle_stiffness. Unselected outputs are empty tensors.
  m.def(
      "implicit_step_backward(Tensor grad_x_new, Tensor grad_v_new, Tensor x, Tensor v, "
      "Tensor v_new, Tensor faces, Tensor face_material, Tensor dm_inv, Tensor face_area, "
      "Tensor hinges, Tensor hinge_material, Tensor hinge_data, Tensor density, "
      "Tensor stretching, Tensor bending, Tensor damping, Tensor gravity, Tensor wind_velocity, "
      "Tensor wind_density, Tensor wind_drag, Tensor external_force, Tensor handle_nodes, "
      "Tensor handle_targets, Tensor handle_stiffness, float dt, int topology_key, "
      "Tensor factor_id, bool[] output_mask) -> Tensor[]");
  // Benchmark helper: the forward's parts timed separately (seconds: assembly, factorization,
  // one solve), averaged over `repeats`.
  m.def(
      "implicit_step_profile(Tensor x, Tensor v, Tensor faces, Tensor face_material, "
      "Tensor dm_inv, Tensor face_area, Tensor hinges, Tensor hinge_material, "
      "Tensor hinge_data, Tensor density, Tensor stretching, Tensor bending, Tensor damping, "
      "Tensor gravity, Tensor wind_velocity, Tensor wind_density, Tensor wind_drag, "
      "Tensor external_force, Tensor handle_nodes, Tensor handle_targets, "
      "Tensor handle_stiffness, float dt, int topology_key, int repeats) -> float[]");
  // Factor and topology bookkeeping.
  m.def("release_factor(Tensor factor_id) -> ()");
  m.def("release_topology(int topology_key) -> ()");
  m.def("factor_memory() -> int[]");  // (bytes held, factors held, limit in bytes)
  m.def("set_factor_memory_limit(int bytes) -> ()");
}

// A Python module with no functions of its own: importing diffcloth._C loads the library above.
#include <Python.h>
extern "C" PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
