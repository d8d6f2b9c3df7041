"""diffcloth: differentiable cloth simulation for PyTorch."""

from .material import Material, list_presets
from .mesh import Mesh, MeshError, grid, load_obj, save_obj
from .scene import Cloth, Handle, Magic, Motion, Obstacle, Scene, Transform, Wind

__version__ = "0.1.0"
from . import ops  # noqa: E402  (loads the C++ operators)
from . import collision, obstacles  # noqa: E402
from .simulator import ClothModel, Control, Simulator, State, StepStatus  # noqa: E402
from .scene import load_scene  # noqa: E402
