"""Built-in scenes of the paper's experiments, constructed in Python.

:func:`wind_scene` is the material-estimation scene of the paper's Table 2 (the same scene as
the embedded config ``diffcloth/configs/wind.json``, see :func:`wind_config_path`).
:func:`table1_scene` is the collision scene of the paper's Table 1, read from the paper's conf
and meshes (``diffcloth/configs/table1``, see :func:`table1_config_path`); :func:`pyramid_scene`
is a cloth thrown into a pyramid built in Python.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .material import Material
from .mesh import Mesh, grid, grid_corners
from .obstacles import inverted_pyramid
from .scene import Cloth, Handle, Obstacle, Scene, Wind
from .scene_config import load_scene
from .tensors import DTYPE

__all__ = ["CONFIG_DIR", "TABLE1_RESOLUTIONS", "pyramid_scene", "table1_config_path",
           "table1_scene", "wind_config_path", "wind_scene"]

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def wind_config_path() -> Path:
    """Path of the embedded default wind scene (ArcSim JSON), readable by ``load_scene``."""
    return CONFIG_DIR / "wind.json"


TABLE1_RESOLUTIONS = (16, 32, 64)


def table1_config_path() -> Path:
    """Path of the embedded Table 1 scene (the paper's ``demo_collision.json``, ArcSim JSON):
    its cloth and obstacle meshes lie in ``meshes/`` beside it; read it with
    ``load_scene(path, convention="paper", check_units=False)``."""
    return CONFIG_DIR / "table1" / "demo_collision.json"


def table1_scene(resolution: int = 16) -> Scene:
    """The collision scene of the paper's Table 1 (its ``demo_collision.json``), at
    ``resolution`` x ``resolution`` cells (16, 32 or 64).

    The cloth is the paper's saved frame ``demo_collision{r}x{r}.obj``: a 1 m square sheet of
    gray-interlock (thickened 2) already crumpled inside an upside-down square pyramid
    (``contain.obj``, rim 1 m square at z = -0.55, apex 0.67 m below, placed by the conf's
    transform), with the frame's node velocities. Read in the paper's convention (its loader
    scales the material file's stretching by 1e3 and its bending by 1e-4, so the sheet is
    stiff in-plane and very limp in bending; :meth:`ModelOptions.paper` as the model); ``dt``
    = 0.02 s (0.04 s frames of 2 steps), proximity repulsion thickness 5 mm and collision
    stiffness 1e6 (the conf's ``magic``), self-collision on; remeshing (disabled in the conf)
    is not modelled. The conf's ``end_time`` is 1 s (50 steps).

    Raises:
        ValueError: a resolution the paper has no mesh for.
    """
    if isinstance(resolution, bool) or resolution not in TABLE1_RESOLUTIONS:
        raise ValueError(f"resolution must be one of {TABLE1_RESOLUTIONS} (the paper's "
                         f"meshes), got {resolution!r}")
    path = table1_config_path()
    data = json.loads(path.read_text())
    data["cloths"][0]["mesh"] = f"meshes/demo_collision{resolution}x{resolution}.obj"
    data["cloths"][0].pop("remeshing", None)  # disabled in the conf, and not modelled
    return load_scene(data, base_dir=path.parent, convention="paper", check_units=False)


def wind_scene(material: str | Material = "gray-interlock", resolution: int = 16,
               size: float = 1.0, wind_speed: float = 5.0, frames: int = 50,
               frame_time: float = 0.04, frame_steps: int = 2) -> Scene:
    """A square cloth hanging from its two top corners in a horizontal wind (paper, Table 2).

    The cloth is a ``resolution`` x ``resolution`` grid of side ``size`` m in the xz plane
    (y = 0, top edge at z = ``size``, vertex ``(i, j)`` has index ``j*(resolution+1)+i``), at
    rest and flat at t = 0; the two top corners are held; the wind blows at ``wind_speed`` m/s
    along +y (perpendicular to the cloth); gravity is 9.8 m/s^2 along -z; no collisions.

    Args:
        material: a preset name (see :func:`diffcloth.list_presets`) or a :class:`Material`
            (used as is, not copied).
        resolution: cells per side (16 gives 289 vertices as in the paper).
        size: side length in m.
        wind_speed: m/s.
        frames: number of frames; ``end_time = frames * frame_time``.
        frame_time: s per frame; ``dt = frame_time / frame_steps``.
        frame_steps: steps per frame.

    Returns:
        A :class:`Scene`.
    """
    if isinstance(material, str):
        material = Material.preset(material)
    elif not isinstance(material, Material):
        raise TypeError(f"material must be a preset name or a Material, got "
                        f"{type(material).__name__}")
    mesh = grid(resolution, resolution, size=size, plane="xz")
    corners = grid_corners(resolution, resolution)
    return Scene(
        cloths=[Cloth(mesh=mesh, material=material)],
        handles=[Handle(nodes=[corners["top_left"], corners["top_right"]])],
        gravity=torch.tensor([0.0, 0.0, -9.8], dtype=DTYPE),
        wind=Wind(velocity=torch.tensor([0.0, float(wind_speed), 0.0], dtype=DTYPE)),
        frame_time=frame_time,
        frame_steps=frame_steps,
        end_time=frames * frame_time,
        disable=["collisions"],
        self_collision=False,
    )


def pyramid_scene(n: int, size: float = 0.9, depth: float = 1.0, drop_speed: float = 3.0,
                  dt: float = 0.02) -> Scene:
    """A ``size`` square cloth of n x n cells just below the rim of an upside-down square
    pyramid (rim 1 m wide, ``depth`` deep, apex at the origin), thrown down at ``drop_speed``."""
    mesh = grid(n, n, size=size, origin=(-size / 2, -size / 2, depth - 0.02))
    v0 = torch.tensor([0.0, 0.0, -drop_speed], dtype=DTYPE)
    return Scene(
        cloths=[Cloth(mesh, Material.preset("gray-interlock"), velocity=v0)],
        obstacles=[Obstacle(Mesh(*inverted_pyramid(1.0, depth)))],
        frame_time=dt, frame_steps=1, self_collision=True,
    )
