"""Scenes as plain data: analytic quads, boxes and spheres, Lambertian and rough
conductor (GGX) materials, one-sided area emitters and a pinhole camera; only what a
scene needs.

Conventions follow Mitsuba 3: a ``rectangle`` is the square [-1, 1]^2 in the xy-plane
(normal +z) mapped by a row-major 4x4 ``to_world``; a ``cube`` is [-1, 1]^3 mapped the
same way; an emitter emits on the side its normal points to. Normals transform by the
inverse transpose of the linear part, so reflections keep them pointing the intended
way. ``rendering.scene.packed.pack`` flattens a scene into the arrays the tracer reads:
boxes become their six faces, so a packed scene is quads + spheres.

Scenes load from JSON (``scene_from_dict`` / ``load_scene``) and are validated where
the value enters: a degenerate shape, a non-finite number, a reflectance outside
[0, 1] or an emitter with negative radiance is an error naming the shape.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch


class SceneError(ValueError):
    """A scene description is invalid."""


def _is_number(x) -> bool:
    """A JSON number: int or float, never a bool (JSON true is no 1), a string or null."""
    import numbers

    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _vec3(value, what: str) -> tuple[float, float, float]:
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
        raise SceneError(f"{what}: expected a list of 3 numbers, got {value!r}")
    items = list(value)
    if not all(_is_number(x) for x in items):
        raise SceneError(f"{what}: expected 3 numbers, got {value!r}")
    v = tuple(float(x) for x in items)
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise SceneError(f"{what}: expected 3 finite numbers, got {value!r}")
    return v


def _matrix(value, what: str) -> torch.Tensor:
    rows = value.tolist() if isinstance(value, torch.Tensor) else value
    if not (
        isinstance(rows, (list, tuple))
        and all(isinstance(r, (list, tuple)) and all(_is_number(x) for x in r) for r in rows)
    ):
        raise SceneError(f"{what}: expected a 3x4 or 4x4 matrix of numbers (a list of rows), got {value!r}")
    try:
        m = torch.tensor(value, dtype=torch.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{what}: expected a 3x4 or 4x4 matrix, got {value!r}") from None
    if m.shape == (3, 4):
        m = torch.cat([m, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
    if m.shape != (4, 4) or not torch.isfinite(m).all():
        raise SceneError(f"{what}: expected a finite 3x4 or 4x4 row-major matrix, got shape {tuple(m.shape)}")
    # singular relative to the matrix's own scale (Hadamard: |det| <= product of column
    # norms), so a scene scaled by 1e-4 or 1e4 is judged as the unscaled one
    columns = torch.linalg.norm(m[:3, :3], dim=0)
    if not columns.min() > 0 or abs(float(torch.linalg.det(m[:3, :3]))) < 1e-9 * float(columns.prod()):
        raise SceneError(f"{what}: the matrix is singular (a degenerate shape)")
    return m


FLOAT32_MAX = 3.4028234663852886e38


BSDFS = ("diffuse", "roughconductor")
ALPHA_RANGE = (1e-2, 1.0)  # GGX roughness a rough conductor accepts (below 0.01: a mirror)


@dataclass(frozen=True)
class Material:
    """Reflectance rho in [0, 1]^3, emitted radiance Le >= 0 (front side) and the BSDF:
    ``diffuse`` (Lambertian, rho / pi) or ``roughconductor`` (GGX with roughness
    ``alpha``, Fresnel factor 1, scaled by rho: ``rendering.tracer.microfacet``); both
    reflect on both sides of a surface."""

    name: str
    reflectance: tuple[float, float, float]
    emission: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bsdf: str = "diffuse"
    alpha: float = 0.0

    def __post_init__(self):
        rho = _vec3(self.reflectance, f"material {self.name!r} reflectance")
        le = _vec3(self.emission, f"material {self.name!r} emission")
        if self.bsdf not in BSDFS:
            raise SceneError(
                f"material {self.name!r}: bsdf {self.bsdf!r}: expected one of {', '.join(BSDFS)}"
            )
        lo, hi = ALPHA_RANGE
        if self.bsdf == "roughconductor":
            if (
                isinstance(self.alpha, bool)
                or not isinstance(self.alpha, (int, float))
                or not lo <= self.alpha <= hi
            ):
                raise SceneError(
                    f"material {self.name!r}: alpha {self.alpha!r}: a roughconductor needs a GGX "
                    f"roughness in [{lo}, {hi}] (0.1: polished metal, 0.3: brushed)"
                )
            object.__setattr__(self, "alpha", float(self.alpha))
        elif self.alpha != 0.0:
            raise SceneError(
                f"material {self.name!r}: alpha {self.alpha!r} is a roughconductor's roughness; "
                'add "bsdf": "roughconductor" or remove alpha'
            )
        if any(not 0.0 <= r <= 1.0 for r in rho):
            raise SceneError(f"material {self.name!r}: reflectance {rho} must lie in [0, 1]")
        if any(not 0 <= e <= FLOAT32_MAX for e in le):
            raise SceneError(
                f"material {self.name!r}: emission {le} must lie in [0, {FLOAT32_MAX:.4g}] "
                "(images are float32)"
            )
        object.__setattr__(self, "reflectance", rho)
        object.__setattr__(self, "emission", le)

    @property
    def emits(self) -> bool:
        return any(e > 0 for e in self.emission)


@dataclass(frozen=True)
class Quad:
    """A parallelogram p0 + a u + b v, (a, b) in [0, 1]^2, with unit normal n."""

    p0: tuple
    u: tuple
    v: tuple
    normal: tuple
    material: str

    @classmethod
    def from_to_world(cls, to_world, material: str, what: str = "rectangle") -> Quad:
        """Mitsuba's rectangle: [-1, 1]^2 x {0} (normal +z) mapped by ``to_world``."""
        m = _matrix(to_world, what)
        corner = m @ torch.tensor([-1.0, -1.0, 0.0, 1.0], dtype=torch.float64)
        u = m[:3, :3] @ torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64)
        v = m[:3, :3] @ torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64)
        n = torch.linalg.inv(m[:3, :3]).T @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        if torch.linalg.norm(torch.linalg.cross(u, v)) <= 1e-9 * torch.linalg.norm(u) * torch.linalg.norm(v):
            raise SceneError(f"{what}: zero area")
        return cls(
            tuple(corner[:3].tolist()),
            tuple(u.tolist()),
            tuple(v.tolist()),
            tuple((n / torch.linalg.norm(n)).tolist()),
            material,
        )

    @property
    def area(self) -> float:
        u, v = torch.tensor(self.u, dtype=torch.float64), torch.tensor(self.v, dtype=torch.float64)
        return float(torch.linalg.norm(torch.linalg.cross(u, v)))


def box_faces(to_world, material: str, what: str = "cube") -> list[Quad]:
    """The six outward-facing faces of Mitsuba's cube [-1, 1]^3 mapped by ``to_world``."""
    m = _matrix(to_world, what)
    faces = []
    # each face of the unit cube as a rectangle frame: (axis to the face, sign)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a, b = [(1, 2), (2, 0), (0, 1)][axis]  # in-plane axes, right-handed with axis
            if sign < 0:
                a, b = b, a  # flip the winding so the normal points outward
            frame = torch.zeros(4, 4, dtype=torch.float64)
            frame[a, 0] = 1.0
            frame[b, 1] = 1.0
            frame[axis, 2] = sign
            frame[axis, 3] = sign
            frame[3, 3] = 1.0
            faces.append(Quad.from_to_world((m @ frame).tolist(), material, f"{what} face"))
    return faces


@dataclass(frozen=True)
class Sphere:
    center: tuple
    radius: float
    material: str

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, "sphere center"))
        object.__setattr__(self, "radius", _number(self.radius, "sphere radius"))
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise SceneError(f"sphere radius {self.radius!r}: expected a finite radius > 0")


@dataclass(frozen=True)
class Camera:
    """Pinhole camera; image row 0 is the top of the picture."""

    origin: tuple = (0.0, 0.0, 3.9)
    target: tuple = (0.0, 0.0, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    vfov_degrees: float = 39.3077

    def __post_init__(self):
        for name in ("origin", "target", "up"):
            object.__setattr__(self, name, _vec3(getattr(self, name), f"camera {name}"))
        object.__setattr__(self, "vfov_degrees", _number(self.vfov_degrees, "camera vfov_degrees"))
        if not 0 < self.vfov_degrees < 180:
            raise SceneError(f"camera vfov_degrees={self.vfov_degrees}: expected (0, 180)")
        forward = torch.tensor(self.target, dtype=torch.float64) - torch.tensor(
            self.origin, dtype=torch.float64
        )
        up = torch.tensor(self.up, dtype=torch.float64)
        if not torch.linalg.norm(forward) > 0 or torch.linalg.norm(
            torch.linalg.cross(forward, up)
        ) <= 1e-9 * torch.linalg.norm(forward) * torch.linalg.norm(up):
            raise SceneError("camera: target must differ from origin and up must not be parallel to the view")

    def frame(self, offset=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, float]:
        """(origin, forward, right, up, tan(vfov / 2)): float64 unit axes of the view, the
        origin in the packed frame (``offset``: the packed ``origin_offset``, subtracted)."""
        origin = torch.tensor(self.origin, dtype=torch.float64)
        forward = torch.tensor(self.target, dtype=torch.float64) - origin
        if offset is not None:
            origin = origin - offset
        forward = forward / torch.linalg.norm(forward)
        right = torch.linalg.cross(forward, torch.tensor(self.up, dtype=torch.float64))
        right = right / torch.linalg.norm(right)
        up = torch.linalg.cross(right, forward)
        return origin, forward, right, up, math.tan(math.radians(self.vfov_degrees) / 2)


# two quads lie on one plane when their planes are this close, relative to the smaller one's
# longest edge (the tracer offsets rays by 1e-4 of the scene's size: closer than that, the
# surfaces are one surface for it)
COPLANAR_TOLERANCE = 1e-4


def _polygon_clip_area(subject, clip) -> float:
    """Area of the intersection of two convex polygons (k, 2) given counter-clockwise
    (Sutherland-Hodgman clipping, then the shoelace formula)."""
    import numpy as np

    out = list(subject)
    for a, b in zip(clip, np.roll(clip, -1, axis=0)):
        edge = b - a
        inside = [float(edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0])) >= 0 for p in out]
        clipped = []
        for k, p in enumerate(out):
            q, q_in = out[k - 1], inside[k - 1]
            if inside[k] != q_in:  # the edge q -> p crosses the clip line
                d = p - q
                denom = edge[0] * d[1] - edge[1] * d[0]
                t = (edge[0] * (a[1] - q[1]) - edge[1] * (a[0] - q[0])) / denom if denom else 0.0
                clipped.append(q + t * d)
            if inside[k]:
                clipped.append(p)
        out = clipped
        if not out:
            return 0.0
    pts = np.array(out)
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _coplanar_overlaps(quads) -> list[tuple[int, int]]:
    """Pairs (i, j) of quads facing the same way on one plane (``COPLANAR_TOLERANCE``) whose
    overlap has a positive area (more than 1e-9 of the smaller quad's)."""
    import numpy as np

    if len(quads) < 2:
        return []
    p0, u, v, n = (
        np.array([getattr(q, k) for q in quads], dtype=np.float64) for k in ("p0", "u", "v", "normal")
    )
    size = np.maximum(np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1))
    area = np.linalg.norm(np.cross(u, v), axis=1)
    corners = np.stack([p0, p0 + u, p0 + u + v, p0 + v], axis=1)  # (Q, 4, 3), in order around
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    i, j = np.nonzero(np.triu(n @ n.T > 1 - 1e-9, k=1))  # parallel, facing the same way
    tol = COPLANAR_TOLERANCE * np.minimum(size[i], size[j])
    near = np.abs(np.einsum("kd,kd->k", p0[j] - p0[i], n[i])) <= tol
    near &= np.all(lo[i] <= hi[j] + tol[:, None], axis=1) & np.all(lo[j] <= hi[i] + tol[:, None], axis=1)
    pairs = []
    for a, b in zip(i[near], j[near]):
        e1 = u[a] / np.linalg.norm(u[a])
        e2 = np.cross(n[a], e1)
        flat = [(corners[k] - p0[a]) @ np.stack([e1, e2], axis=1) for k in (a, b)]
        flat = [f if _ccw(f) else f[::-1] for f in flat]
        if _polygon_clip_area(flat[0], flat[1]) > 1e-9 * min(area[a], area[b]):
            pairs.append((int(a), int(b)))
    return pairs


def _ccw(polygon) -> bool:
    x, y = polygon[:, 0], polygon[:, 1]
    return float((x * (y[[1, 2, 3, 0]] - y[[3, 0, 1, 2]])).sum()) > 0


@dataclass
class Scene:
    materials: dict
    quads: list = field(default_factory=list)
    spheres: list = field(default_factory=list)
    camera: Camera = field(default_factory=Camera)
    name: str = "scene"

    def __post_init__(self):
        for shape in [*self.quads, *self.spheres]:
            if shape.material not in self.materials:
                raise SceneError(
                    f"shape uses material {shape.material!r}, which the scene does not "
                    f"define (materials: {', '.join(self.materials)})"
                )
        for s in self.spheres:
            if self.materials[s.material].emits:
                raise SceneError("emissive spheres are not supported; use an emissive rectangle")
        if not self.quads and not self.spheres:
            raise SceneError(f"scene {self.name!r} has no shapes")
        self._refuse_coincident_shapes()

    def _refuse_coincident_shapes(self) -> None:
        """Two quads on the same surface, facing the same way and overlapping by a positive
        area, would count that surface, and an emitter's light, twice (a light copied with a
        tiny offset doubles it; one covering half of another adds half): refused, naming
        both; overlapping quads of one non-emitting material are one surface either way and
        pass. "The same surface" is judged relative to the two shapes' own size (their
        planes within ``COPLANAR_TOLERANCE`` of the smaller one's longest edge), never to
        the scene's farthest coordinate, so a far-away shape changes nothing. Quads back to
        back (a box on the floor) and quads that only share an edge are not refused.
        Identical spheres are refused likewise."""
        for i, j in _coplanar_overlaps(self.quads):
            qi, qj = self.quads[i], self.quads[j]
            emits = self.materials[qi.material].emits or self.materials[qj.material].emits
            if qi.material == qj.material and not emits:
                continue  # one surface of one material either way (boxes joined at a corner)
            why = "counts its light twice" if emits else "has two materials, and a ray picks either"
            raise SceneError(
                f"quads {i} and {j} (materials {qi.material!r}, {qj.material!r}) overlap on the same plane, "
                f"facing the same way: the overlap {why}; remove one, or move one off the other's plane"
            )
        seen: dict = {}
        for i, s in enumerate(self.spheres):
            key = (tuple(c / s.radius for c in s.center), s.radius)
            for k, (center, radius) in seen.items():
                if abs(radius - s.radius) <= 1e-9 * s.radius and max(
                    abs(a - b) for a, b in zip(center, key[0])
                ) * min(radius, s.radius) <= 1e-9 * s.radius * max(1.0, *map(abs, key[0])):
                    raise SceneError(f"spheres {k} and {i} coincide (centre {s.center}, radius {s.radius})")
            seen[i] = key

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo, hi) float64 corners of the axis-aligned box around all shapes."""
        pts = []
        for q in self.quads:
            p0, u, v = (torch.tensor(x, dtype=torch.float64) for x in (q.p0, q.u, q.v))
            pts += [p0, p0 + u, p0 + v, p0 + u + v]
        for sp in self.spheres:
            c = torch.tensor(sp.center, dtype=torch.float64)
            pts += [c - sp.radius, c + sp.radius]
        stacked = torch.stack(pts)
        return stacked.min(0).values, stacked.max(0).values

    def center(self) -> torch.Tensor:
        """The frame origin of ``pack``: the bounding box's centre when the scene lies away
        from the world origin (farther than its own size), else the world origin itself
        (so scenes around the origin, the built-in ones, are traced as given)."""
        lo, hi = self.bounds()
        center = (lo + hi) / 2
        return center if float(center.abs().max()) > self.extent() else torch.zeros(3, dtype=torch.float64)

    def extent(self) -> float:
        """Half the largest side of the scene's bounding box: its size, for ray offsets and
        guide cells (translation-invariant; 1 for the Cornell box)."""
        lo, hi = self.bounds()
        return max(float((hi - lo).max()) / 2, 1e-30)


SHAPE_KEYS = {
    "rectangle": {"to_world", "material"},
    "cube": {"to_world", "material"},
    "sphere": {"center", "radius", "material"},
}
SCENE_KEYS = {"name", "materials", "shapes", "camera"}
MATERIAL_KEYS = {"reflectance", "emission", "bsdf", "alpha"}
CAMERA_KEYS = {"origin", "target", "up", "vfov_degrees"}


def _keys(d, what: str, allowed: set, required: set = frozenset()) -> dict:
    """``d`` as a dict whose keys are all known and hold every required one."""
    if not isinstance(d, dict):
        raise SceneError(f"{what}: expected an object ({{...}}), got {type(d).__name__}")
    unknown, missing = set(d) - allowed, set(required) - set(d)
    if unknown:
        raise SceneError(
            f"{what}: unknown key(s) {', '.join(sorted(map(str, unknown)))}; "
            f"expected {', '.join(sorted(allowed))}"
        )
    if missing:
        raise SceneError(f"{what}: missing key(s) {', '.join(sorted(missing))}")
    return d


def _number(value, what: str) -> float:
    if not _is_number(value):
        raise SceneError(f"{what}: expected a number, got {value!r}")
    return float(value)


def _name(value, what: str) -> str:
    if not isinstance(value, str):
        raise SceneError(f"{what}: expected a name (a string), got {value!r}")
    return value


def scene_from_dict(d: dict) -> Scene:
    """A Scene from its JSON form: {"materials": {name: {...}}, "shapes": [...], "camera": {...}}.

    Unknown and missing keys and values of the wrong type are SceneErrors naming where
    they are (a typo must not silently fall back to a default)."""
    _keys(d, "scene", SCENE_KEYS, {"materials", "shapes"})
    mats = _keys(
        d["materials"], "materials", set(d["materials"]) if isinstance(d["materials"], dict) else set()
    )
    materials = {
        name: Material(name, **_keys(m, f"material {name!r}", MATERIAL_KEYS, {"reflectance"}))
        for name, m in mats.items()
    }
    if not isinstance(d["shapes"], list):
        raise SceneError(f"shapes: expected a list, got {type(d['shapes']).__name__}")
    quads, spheres = [], []
    for i, s in enumerate(d["shapes"]):
        kind = s.get("type") if isinstance(s, dict) else None
        what = f"shape {i} ({kind!r})"
        if not isinstance(kind, str) or kind not in SHAPE_KEYS:
            raise SceneError(f"{what}: expected type rectangle, cube or sphere")
        _keys(s, what, SHAPE_KEYS[kind] | {"type"}, SHAPE_KEYS[kind])
        if _name(s["material"], f"{what} material") not in materials:
            raise SceneError(
                f"{what}: the scene does not define material {s['material']!r} "
                f"(known: {', '.join(materials)})"
            )
        if kind == "rectangle":
            quads.append(Quad.from_to_world(s["to_world"], s["material"], what))
        elif kind == "cube":
            quads.extend(box_faces(s["to_world"], s["material"], what))
        else:
            spheres.append(Sphere(s["center"], _number(s["radius"], f"{what} radius"), s["material"]))
    camera = Camera(**_keys(d.get("camera", {}), "camera", CAMERA_KEYS))
    return Scene(materials, quads, spheres, camera, _name(d.get("name", "scene"), "scene name"))


def load_scene(path) -> Scene:
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"--scene {path}: not a file (a built-in name or a .json scene file)")
    try:
        return scene_from_dict(json.loads(path.read_text()))
    except json.JSONDecodeError as err:
        raise SceneError(f"{path}: not valid JSON ({err})") from err
    except UnicodeDecodeError as err:
        raise SceneError(f"{path}: not a text (JSON) file ({err.reason})") from err
