"""diffcloth: differentiable cloth simulation for PyTorch.

The C++ operators load with :mod:`diffcloth.ops`; users work with :class:`Simulator`,
:class:`Scene` and the classes below, and with :func:`diffcloth.collision.project` for the
standalone differentiable projection layer.
"""

from . import (
    collision,
    obstacles,
    ops,  # loads the C++ operators first
)
from .material import Material, list_presets
from .mesh import Mesh, MeshError, grid
from .mesh_io import load_obj, save_obj
from .scene import (
    Cloth,
    Handle,
    Magic,
    ModelOptions,
    Motion,
    Obstacle,
    Scene,
    Transform,
    Wind,
)
from .scene_config import load_scene
from .simulator import ClothModel, Control, Parameters, Simulator, State, StepStatus

__version__ = "0.1.0"

__all__ = [
    "Cloth", "ClothModel", "Control", "Handle", "Magic", "Material", "Mesh", "MeshError",
    "ModelOptions", "Motion", "Obstacle", "Parameters", "Scene", "Simulator", "State", "StepStatus",
    "Transform", "Wind",
    "collision", "grid", "list_presets", "load_obj", "load_scene", "obstacles", "ops",
    "save_obj",
]
