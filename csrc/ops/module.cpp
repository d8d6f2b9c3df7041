// Python module entry point of diffcloth._C: importing it runs the static TORCH_LIBRARY
// registrations. Exactly one such stub may exist in the extension.
#include <Python.h>

PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
