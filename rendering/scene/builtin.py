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
* ``uplight``: the Cornell box with its light turned to face the ceiling, 0.05 below
  it, over an opaque white plate (0.6 x 0.52, 0.01 thick) just under the light: every
  visible surface is lit indirectly, from the bright patch of ceiling (Mueller et al.
  2017's "indirect diffuse illumination" Cornell box).
* ``door``: Veach's "door ajar" idea: the Cornell box without its light, whose right
  wall (x = 1) has a door 0.3 wide and 1.4 high, opened onto a closed side room
  (x in [1, 2]) that holds the light on its ceiling near its far wall; light reaches
  the main room only through the door.
* ``door-glossy``: the ``door`` scene whose floor is a rough conductor (GGX, alpha 0.2,
  reflectance 0.9): light through the door reaches the walls by a glossy reflection.
* ``boxes``: the Cornell box's room and light with its two boxes replaced by a 10 x 10
  grid of white boxes on the floor (half-width 0.07, heights 0.05-0.32 by a fixed
  pattern): 606 quads, the scene that shows the BVH (time per sample against the
  Cornell box's 18 quads).
"""

from __future__ import annotations

import copy

from .description import Scene, SceneError, scene_from_dict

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


def _panel(center, half_u, half_v, material):
    """A rectangle centred at ``center`` with half-edges ``half_u``, ``half_v``; its normal
    (and, for an emitter, the side it emits to) is half_u x half_v."""
    n = [
        half_u[1] * half_v[2] - half_u[2] * half_v[1],
        half_u[2] * half_v[0] - half_u[0] * half_v[2],
        half_u[0] * half_v[1] - half_u[1] * half_v[0],
    ]
    length = sum(c * c for c in n) ** 0.5
    n = [c / length for c in n]
    to_world = [[half_u[i], half_v[i], n[i], center[i]] for i in range(3)]
    return _rect(to_world, material)


def _uplight() -> dict:
    d = copy.deepcopy(CORNELL_BOX)
    d["name"] = "uplight"
    d["shapes"] = [s for s in d["shapes"] if s.get("material") != "light"]
    d["shapes"] += [
        _panel([0, 0.95, 0.01], [0.23, 0, 0], [0, 0, -0.19], "light"),  # facing +y: the ceiling
        {
            "type": "cube",
            "material": "white",
            "to_world": [[0.3, 0, 0, 0], [0, 0.005, 0, 0.94], [0, 0, 0.26, 0.01]],
        },
    ]
    return d


def _door(name: str = "door", door_z: float = 0.15, light_scale: float = 4.0) -> dict:
    """The Cornell box whose right wall has a door (z in [-door_z, door_z], y up to 0.4)
    into a side room lit by a small ceiling light near its far wall: light reaches the
    box only through the door."""
    d = copy.deepcopy(CORNELL_BOX)
    d["name"] = name
    d["materials"]["light"]["emission"] = [light_scale * c for c in LIGHT_RADIANCE]
    # floor, ceiling and back wall (the first three shapes) and the two boxes stay; the side
    # walls and the light are rebuilt
    d["shapes"] = d["shapes"][:3] + [s for s in d["shapes"] if s["type"] == "cube"]
    door_top = 0.4
    d["shapes"] += [
        _panel([-1, 0, 0], [0, 0, 1], [0, 1, 0], "red"),  # left wall
        # right wall (x = 1) around the door
        _panel([1, 0, (-1 - door_z) / 2], [0, 0, (1 - door_z) / 2], [0, 1, 0], "green"),
        _panel([1, 0, (1 + door_z) / 2], [0, 0, (1 - door_z) / 2], [0, 1, 0], "green"),
        _panel([1, (1 + door_top) / 2, 0], [0, 0, door_z], [0, (1 - door_top) / 2, 0], "green"),
        # the side room x in [1, 2]: floor, ceiling, back, front, far wall
        _panel([1.5, -1, 0], [0.5, 0, 0], [0, 0, 1], "white"),
        _panel([1.5, 1, 0], [0.5, 0, 0], [0, 0, 1], "white"),
        _panel([1.5, 0, -1], [0.5, 0, 0], [0, 1, 0], "white"),
        _panel([1.5, 0, 1], [0.5, 0, 0], [0, 1, 0], "white"),
        _panel([2, 0, 0], [0, 0, 1], [0, 1, 0], "white"),
        _panel([1.7, 0.99, 0], [0.2, 0, 0], [0, 0, 0.2], "light"),  # facing -y, near the far wall
    ]
    return d


def _door_glossy() -> dict:
    """The door scene whose floor is rough metal (a GGX conductor, alpha 0.2): the light
    that falls through the door onto the floor is reflected in a glossy lobe towards the
    walls, a path NEE cannot find from them (the light hides in the side room)."""
    d = _door("door-glossy")
    d["materials"]["metal"] = {"reflectance": [0.9, 0.9, 0.9], "bsdf": "roughconductor", "alpha": 0.2}
    d["shapes"][0] = dict(d["shapes"][0], material="metal")  # the floor
    return d


def _window() -> dict:
    """The Cornell box without its ceiling light, lit only through a small window in its
    left wall (y in [0.2, 0.6], z in [-0.2, 0.2]) by a large emitter outside: a 2 x 2
    panel at x = -2 facing the window, in a closed white annex x in [-2, -1]. NEE picks
    points on the large emitter, and most are hidden behind the wall."""
    d = copy.deepcopy(CORNELL_BOX)
    d["name"] = "window"
    d["materials"]["sky"] = {"reflectance": [0.0, 0.0, 0.0], "emission": [6.0, 6.0, 6.0]}
    d["shapes"] = [s for s in d["shapes"] if s.get("material") not in ("light", "red")]
    w_lo, w_hi, w_z = 0.2, 0.6, 0.2
    d["shapes"] += [
        # the left wall (x = -1, facing +x) around the window
        _panel([-1, (-1 + w_lo) / 2, 0], [0, 0, -1], [0, (w_lo + 1) / 2, 0], "red"),
        _panel([-1, (w_hi + 1) / 2, 0], [0, 0, -1], [0, (1 - w_hi) / 2, 0], "red"),
        _panel(
            [-1, (w_lo + w_hi) / 2, (-1 - w_z) / 2], [0, 0, -(1 - w_z) / 2], [0, (w_hi - w_lo) / 2, 0], "red"
        ),
        _panel(
            [-1, (w_lo + w_hi) / 2, (1 + w_z) / 2], [0, 0, -(1 - w_z) / 2], [0, (w_hi - w_lo) / 2, 0], "red"
        ),
        # the annex x in [-2, -1]: floor, ceiling, back, front (facing inwards), the sky panel
        _panel([-1.5, -1, 0], [0.5, 0, 0], [0, 0, -1], "white"),
        _panel([-1.5, 1, 0], [0.5, 0, 0], [0, 0, 1], "white"),
        _panel([-1.5, 0, -1], [0.5, 0, 0], [0, 1, 0], "white"),
        _panel([-1.5, 0, 1], [-0.5, 0, 0], [0, 1, 0], "white"),
        _panel([-1.99, 0, 0], [0, 0, -1], [0, 1, 0], "sky"),  # facing +x, towards the window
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
    "uplight": _uplight,
    "door": _door,
    # the door ajar: a gap of 0.05 instead of 0.3, the light 6x brighter (about the same flux)
    "door-ajar": lambda: _door("door-ajar", door_z=0.025, light_scale=24.0),
    "window": _window,
    "door-glossy": _door_glossy,
}


def builtin_scene(name: str) -> Scene:
    if name not in BUILTIN:
        raise SceneError(f"scene {name!r}: expected one of {', '.join(BUILTIN)} or a .json file")
    return scene_from_dict(copy.deepcopy(BUILTIN[name]()))
