"""Scene description: water, tank, electrodes, amplifier, objects, workspace.

A scene file (``models/scenes/*.toml``) speaks millimetres, microsiemens per
centimetre and microvolts, the units of the paper; :func:`load_scene` converts
once, at this edge, and everything inside the package is SI.

Frames: the tank frame has its origin at the water surface above the tank
centre, z up. The water fills ``-water_depth_m <= z <= 0``. The carriage
position is the (x, y) of the centre of the electrode cross; the electrode
tips sit ``electrodes.depth_m`` below the surface.

This module is the one place to import the scene from; it is made of:

- :mod:`electrolocation.models.schema`: the file's vocabulary (materials, field models, tables,
  keys, their types and units) and :class:`SceneError`;
- :mod:`electrolocation.models.scene_data`: the dataclasses (:class:`Scene` and its parts), with
  :meth:`Scene.replace` (one setting, by the file's dotted key) and :meth:`Scene.to_toml`;
- :mod:`electrolocation.models.loader`: reading a file (:func:`parse_scene`, :func:`load_scene`);
- :mod:`electrolocation.models.scene_toml`: writing one back (comments are not kept);
- :mod:`electrolocation.models.clutter`: generated clutter, the ``[[clutter]]`` tables.
"""

from electrolocation.models.loader import (DEFAULT_SCENE, builtin_scenes, load_scene, mesh_ellipsoid, parse_scene,
                                           scenes_dir)
from electrolocation.models.scene_data import (Amplifier, Box, Electrodes, Identify, ImageGrid, Imperfections, Scene,
                                               SceneObject)
from electrolocation.models.schema import (DOUBLE_LAYER_DEFAULTS, FIELD_COLUMNS, FIELD_MODELS, FIELD_SHAPES, FIELD_SPHERES,
                                           IMPERFECTION_KEYS, INTERFACES, MATERIALS_S_PER_M, SERIES_X_MAX, SHAPES,
                                           SceneError, models_dir, series_min_gap_m)

__all__ = ["Amplifier", "Box", "DEFAULT_SCENE", "DOUBLE_LAYER_DEFAULTS", "Electrodes", "FIELD_COLUMNS", "FIELD_MODELS",
           "FIELD_SHAPES", "FIELD_SPHERES", "IMPERFECTION_KEYS", "INTERFACES", "Identify", "ImageGrid", "Imperfections",
           "MATERIALS_S_PER_M",
           "SERIES_X_MAX", "SHAPES", "Scene", "SceneError", "SceneObject", "builtin_scenes", "load_scene",
           "mesh_ellipsoid", "models_dir", "parse_scene", "scenes_dir", "series_min_gap_m"]
