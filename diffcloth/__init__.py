"""diffcloth: differentiable cloth simulation for PyTorch.

The C++ operators load with :mod:`diffcloth.ops`; users work with :class:`Simulator`,
:class:`Scene` and the classes below, and with :func:`diffcloth.collision.project` for the
standalone differentiable projection layer.

The names below load on first use (``import diffcloth`` alone imports neither torch nor the
operators, so that ``diffcloth --version`` answers at once); ``from diffcloth import X`` and
``diffcloth.X`` work as for any module.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> the module that defines it (submodules map to themselves)
_EXPORTS = {
    "collision": None, "obstacles": None, "ops": None,
    "BatchSimulator": "batch",
    "Material": "material", "list_presets": "material",
    "Mesh": "mesh", "MeshError": "mesh", "grid": "mesh",
    "load_obj": "mesh_io", "save_obj": "mesh_io",
    "Cloth": "scene", "Handle": "scene", "Magic": "scene", "ModelOptions": "scene",
    "Motion": "scene", "Obstacle": "scene", "Scene": "scene", "Transform": "scene",
    "Wind": "scene",
    "load_scene": "scene_config",
    "ClothModel": "simulator", "Control": "simulator", "Parameters": "simulator",
    "Simulator": "simulator", "State": "simulator", "StepStatus": "simulator",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'diffcloth' has no attribute {name!r}")
    importlib.import_module(".ops", __name__)  # the C++ operators and their autograd first
    module = importlib.import_module(f".{_EXPORTS[name] or name}", __name__)
    value = module if _EXPORTS[name] is None else getattr(module, name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
