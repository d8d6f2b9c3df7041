// The schemas of the step's operators (the collision and proximity operators declare theirs
// beside their kernels, with TORCH_LIBRARY_FRAGMENT). Kernels are registered next to their
// code; autograd formulas are registered from Python (diffcloth/ops.py).
#include <torch/library.h>

#include "ops/step_inputs.h"

TORCH_LIBRARY(diffcloth, m) {
  // One implicit Euler step; the inputs are declared in core/step_inputs.h. Returns x', v'
  // (n,3), the id of the factor kept for the backward (-1 if none) and a float64 report: the
  // Newton iterations taken, the residual reached (-1 for the linearized step), the implicit
  // contact's pairs and those with friction, then per energy (implicit_step_energies) the
  // elements it assembled (0: not run).
  m.def("implicit_step(" DC_STEP_SCHEMA "bool keep_factor) -> (Tensor, Tensor, Tensor, Tensor)");
  // Backward of implicit_step: output_mask selects the differentiable inputs, in order;
  // unselected outputs are empty tensors.
  m.def("implicit_step_backward(Tensor grad_x_new, Tensor grad_v_new, Tensor v_new, " DC_STEP_SCHEMA
        "Tensor factor_id, bool[] output_mask) -> Tensor[]");
  // Benchmark helper: the forward's parts timed separately (seconds: assembly, factorization,
  // one solve), averaged over `repeats`.
  m.def("implicit_step_profile(" DC_STEP_SCHEMA "int repeats) -> float[]");
  // The names of the step's tensor inputs, whether each is differentiable, its scalar inputs,
  // the tensors' shapes and the scalars' schema types.
  m.def("implicit_step_inputs() -> (str[], int[], str[], str[], str[])");
  // Each tensor input's check (InputCheck's name) and doc, in the same order.
  m.def("implicit_step_input_docs() -> (str[], str[])");
  // The bits of model_flags (core/step_inputs.h): names, bits, what each means.
  m.def("implicit_step_model_flags() -> (str[], int[], str[])");
  // The names of the step's energies, in the order of implicit_step's report.
  m.def("implicit_step_energies() -> str[]");
  // The seconds of this thread's last implicit_step: factorizations, solves, the implicit
  // contact's own work, then each energy's assembly (0: not run).
  m.def("implicit_step_last_seconds() -> float[]");
  // The linear solves of this thread's implicit steps so far (backward: of their backwards),
  // single and batched: factorizations, preconditioned solves, their iterations, fallbacks
  // (core/factor_reuse.h).
  m.def("implicit_step_solver_totals(bool backward) -> int[]");
  // Factor and topology bookkeeping.
  m.def("release_factor(Tensor factor_id) -> ()");
  m.def("release_topology(int topology_key) -> ()");
  m.def("factor_memory() -> int[]");  // (bytes held, factors held, limit in bytes)
  m.def("set_factor_memory_limit(int bytes) -> ()");
  // How CHOLMOD's OpenMP regions run in the step's factorizations (core/cholmod_openmp.h):
  // "inline" or "inactive"; the setter switches the plain calls on or off, returns whether on.
  m.def("cholmod_openmp_regions() -> str");
  m.def("set_cholmod_inline_regions(bool on) -> bool");
}

// A Python module with no functions of its own: importing diffcloth._C loads the library above.
#include <Python.h>
extern "C" PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
