// Python module entry point of diffcloth._C: importing it runs the static TORCH_LIBRARY
// registrations. Weak, so that the entry point defined next to the library's schemas (the
// step ops' registration file) takes precedence when both are linked into the extension.
#include <Python.h>

extern "C" __attribute__((weak)) PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
