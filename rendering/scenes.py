"""Built-in scenes: ``cornell-box`` (Mitsuba 3's ``cornell_box()``), ``occluded`` and
``furnace``. Each is a JSON-shaped dict, so users can save one and edit it.

* ``cornell-box``: geometry, reflectances, emitter and camera exactly as Mitsuba 3's
  ``cornell_box()`` (``mitsuba.cornell_box()`` in its Python API): walls, floor and ceiling are the
  square [-1, 1]^2 mapped by 4x4 matrices; the light is a 0.46 x 0.38 rectangle at
  y = 0.99 emitting downwards; two white boxes.
* ``occluded``: the Cornell box with its light shut in a lamp housing: a white
  shade (a cube flattened to 0.01 thick) 0.04 below the light covers x in
  [-0.5, 0.5], z in [-0.45, 0.5], and three white side panels close the gap between
  shade and ceiling on the left, right and front. The housing opens only towards the
  back wall, through a slit 0.04 high above the shade's back edge (z = -0.45), so
  light reaches what the camera sees only through that slit.
* ``furnace``: a closed cube of albedo 0.5 whose every face also emits Le = 1; the
  radiance is Le / (1 - rho) = 2 everywhere (the analytic test).
* ``boxes``: the Cornell box's room and light with its two boxes replaced by a 10 x 10
  grid of white boxes on the floor (half-width 0.07, heights 0.05-0.32 by a fixed
  pattern): 606 quads, the scene that shows the BVH (time per sample against the
  Cornell box's 18 quads).
"""

from __future__ import annotations

import copy

from .scene import Scene, SceneError, scene_from_dict

WHITE = (0.885809, 0.698859, 0.666422)
GREEN = (0.105421, 0.37798, 0.076425)
RED = (0.570068, 0.0430135, 0.0443706)
LIGHT_RADIANCE = (18.387, 13.9873, 6.75357)


def _rect(to_world, material):
    return {"type": "rectangle", "to_world": to_world, "material": material}


CORNELL_BOX = {
    "name": "cornell-box",
    "materials": {
        "white": {"reflectance": WHITE},
        "green": {"reflectance": GREEN},
        "red": {"reflectance": RED},
        "light": {"reflectance": WHITE, "emission": LIGHT_RADIANCE},
    },
    "shapes": [
        _rect([[1, 0, 0, 0], [0, 0, 1, -1], [0, -1, 0, 0]], "white"),  # floor
        _rect([[1, 0, 0, 0], [0, 0, -1, 1], [0, 1, 0, 0]], "white"),  # ceiling
        _rect([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -1]], "white"),  # back wall
        _rect([[0, 0, -1, 1], [0, 1, 0, 0], [1, 0, 0, 0]], "green"),  # right wall (x = +1)
        _rect([[0, 0, 1, -1], [0, 1, 0, 0], [-1, 0, 0, 0]], "red"),  # left wall (x = -1)
        _rect([[0.23, 0, 0, 0], [0, 0, -0.19, 0.99], [0, 0.19, 0, 0.01]], "light"),
        {
            "type": "cube",
            "material": "white",  # small box
            "to_world": [[0.286891, 0, -0.087712, 0.335], [0, 0.3, 0, -0.7], [0.087712, 0, 0.286891, 0.38]],
        },
        {
            "type": "cube",
            "material": "white",  # large box
            "to_world": [[0.28491, 0, 0.093949, -0.33], [0, 0.61, 0, -0.4], [-0.093949, 0, 0.28491, -0.28]],
        },
    ],
    "camera": {"origin": [0, 0, 3.9], "target": [0, 0, 0], "up": [0, 1, 0], "vfov_degrees": 39.3077},
}


def _occluded() -> dict:
    d = copy.deepcopy(CORNELL_BOX)
    d["name"] = "occluded"
    shade_y, top = 0.95, 1.0  # shade centre height; the ceiling
    d["shapes"] += [
        # the shade: x in [-0.5, 0.5], z in [-0.45, 0.5], 0.01 thick
        {
            "type": "cube",
            "material": "white",
            "to_world": [[0.5, 0, 0, 0], [0, 0.005, 0, shade_y], [0, 0, 0.475, 0.025]],
        },
        # side panels from the shade up to the ceiling: left (x = -0.5), right, front (z = 0.5)
        {
            "type": "cube",
            "material": "white",
            "to_world": [
                [0.005, 0, 0, -0.5],
                [0, (top - shade_y) / 2, 0, (top + shade_y) / 2],
                [0, 0, 0.475, 0.025],
            ],
        },
        {
            "type": "cube",
            "material": "white",
            "to_world": [
                [0.005, 0, 0, 0.5],
                [0, (top - shade_y) / 2, 0, (top + shade_y) / 2],
                [0, 0, 0.475, 0.025],
            ],
        },
        {
            "type": "cube",
            "material": "white",
            "to_world": [
                [0.5, 0, 0, 0],
                [0, (top - shade_y) / 2, 0, (top + shade_y) / 2],
                [0, 0, 0.005, 0.5],
            ],
        },
    ]
    return d


def _boxes() -> dict:
    d = copy.deepcopy(CORNELL_BOX)
    d["name"] = "boxes"
    d["shapes"] = [s for s in d["shapes"] if s["type"] != "cube"]
    half = 0.07
    for i in range(10):
        for j in range(10):
            height = 0.05 + 0.03 * ((3 * i + 7 * j) % 10)
            x, z = -0.81 + 0.18 * i, -0.81 + 0.18 * j
            d["shapes"].append(
                {
                    "type": "cube",
                    "material": "white",
                    "to_world": [[half, 0, 0, x], [0, height / 2, 0, -1 + height / 2], [0, 0, half, z]],
                }
            )
    return d


FURNACE = {
    "name": "furnace",
    "materials": {"glow": {"reflectance": [0.5, 0.5, 0.5], "emission": [1.0, 1.0, 1.0]}},
    # the inside of a cube: six rectangles facing inwards
    "shapes": [
        _rect([[1, 0, 0, 0], [0, 0, 1, -1], [0, -1, 0, 0]], "glow"),
        _rect([[1, 0, 0, 0], [0, 0, -1, 1], [0, 1, 0, 0]], "glow"),
        _rect([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -1]], "glow"),
        _rect([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 1]], "glow"),
        _rect([[0, 0, -1, 1], [0, 1, 0, 0], [1, 0, 0, 0]], "glow"),
        _rect([[0, 0, 1, -1], [0, 1, 0, 0], [-1, 0, 0, 0]], "glow"),
    ],
    "camera": {"origin": [0, 0, 0.5], "target": [0, 0, -1], "up": [0, 1, 0], "vfov_degrees": 60.0},
}

BUILTIN = {
    "cornell-box": lambda: CORNELL_BOX,
    "occluded": _occluded,
    "furnace": lambda: FURNACE,
    "boxes": _boxes,
}


def builtin_scene(name: str) -> Scene:
    if name not in BUILTIN:
        raise SceneError(f"scene {name!r}: expected one of {', '.join(BUILTIN)} or a .json file")
    return scene_from_dict(copy.deepcopy(BUILTIN[name]()))
