"""The packed scene: the arrays both tracer cores read, built once per render.

``pack(scene)`` flattens a ``Scene`` (``rendering.scene.description``): boxes are their
six quads, materials are indices, and positions are taken relative to
``Scene.center()`` (subtracted in float64: radiance does not change under translation,
and a scene far from the origin keeps the precision of one at it). ``tensors`` is the
torch core's form (float64 shapes, plus the float32 projections its quad test uses);
``compiled`` the compiled core's (numpy arrays grouped as its path loop takes them, and
the BVH), built on first use. For a quad p0 + a u + b v with unit normal n the dual
vectors u* = (v x n) / (u . (v x n)), v* = (n x u) / (v . (n x u)) give a point's
coordinates (a, b) = ((p - p0) . u*, (p - p0) . v*) on the quad.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from .bvh import build_bvh


@dataclass(frozen=True)
class CompiledScene:
    """The compiled core's scene: tuples of float64 / int64 arrays, each unpacked once by
    the path loop (``rendering.tracer.pathtracer_numba``)."""

    camera: np.ndarray  # (13,) origin, forward, right, up (3 each), tan(vfov / 2)
    shapes: tuple  # quads (12, Q) p0 n u* v* (a column per quad), n_quads, spheres (S, 4) centre radius
    bvh: tuple  # lo (M, 3), hi (M, 3), second, start, count (M,), order (Q + S,): scene.bvh.BVH
    materials: tuple  # quad normals (Q, 3), material per primitive (Q + S,), reflectance, emission
    # (K, 3), GGX roughness alpha (K,) (0: diffuse)
    lights: tuple  # emitter quads (E,), their area CDF (E,), quad p0 / u / v (Q, 3), emitting area
    scale: float  # half the scene's largest side: ray offsets are 1e-4 of it


class PackedScene:
    """A scene as the tracer reads it; ``tensors`` and ``compiled`` describe the same shapes."""

    def __init__(self, scene):
        self.scene = scene
        self.tensors = _tensors(scene)

    @functools.cached_property
    def compiled(self) -> CompiledScene:
        return _compiled(self.scene, self.tensors)


def pack(scene) -> PackedScene:
    """The packed form of ``scene`` (the BVH is built on the first use of ``compiled``)."""
    return PackedScene(scene)


def quad_duals(tensors: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q, 3) float64 dual vectors u*, v* of the packed quads (the module's docstring)."""
    u, v, n = tensors["quad_u"].double(), tensors["quad_v"].double(), tensors["quad_n"].double()
    vn, nu = torch.linalg.cross(v, n), torch.linalg.cross(n, u)
    return vn / (u * vn).sum(-1, keepdim=True), nu / (v * nu).sum(-1, keepdim=True)


def _tensors(scene) -> dict:
    """float64 tensors: quads (Q, ...), spheres (S, ...), per-shape materials, emitters;
    ``quad_frame`` (3Q, 3) stacks n, u* and v* per quad and ``quad_frame_p0`` (3Q,) holds
    p0 . n, p0 . u*, p0 . v* (float32, as the torch core's quad test runs); ``scale`` is
    half the box's largest side; ``emitter_area`` the emitters' total area."""
    names = list(scene.materials)
    mat = {n: i for i, n in enumerate(names)}
    center = scene.center()

    def rows(values, width):
        return torch.tensor(values, dtype=torch.float64).reshape(-1, width)

    emitters = [i for i, q in enumerate(scene.quads) if scene.materials[q.material].emits]
    t = {
        "quad_p0": rows([q.p0 for q in scene.quads], 3) - center,
        "quad_u": rows([q.u for q in scene.quads], 3),
        "quad_v": rows([q.v for q in scene.quads], 3),
        "quad_n": rows([q.normal for q in scene.quads], 3),
        "quad_area": rows([q.area for q in scene.quads], 1).flatten(),
        "quad_material": torch.tensor([mat[q.material] for q in scene.quads], dtype=torch.int64),
        "sphere_center": rows([s.center for s in scene.spheres], 3) - center,
        "sphere_radius": rows([s.radius for s in scene.spheres], 1).flatten(),
        "sphere_material": torch.tensor([mat[s.material] for s in scene.spheres], dtype=torch.int64),
        "reflectance": rows([scene.materials[n].reflectance for n in names], 3),
        "emission": rows([scene.materials[n].emission for n in names], 3),
        "alpha": rows([scene.materials[n].alpha for n in names], 1).flatten(),  # 0: diffuse
        "emitters": torch.tensor(emitters, dtype=torch.int64),
        "scale": scene.extent(),
        "origin_offset": center,
    }
    ustar, vstar = quad_duals(t)
    frame = torch.cat([t["quad_n"], ustar, vstar])  # (3Q, 3)
    t["quad_frame"] = frame.float()
    t["quad_frame_p0"] = (frame * t["quad_p0"].repeat(3, 1)).sum(-1).float()
    t["emitter_area"] = float(t["quad_area"][t["emitters"]].sum()) if emitters else 0.0
    return t


def _compiled(scene, t: dict) -> CompiledScene:
    def array(x, dtype=np.float64):
        return np.ascontiguousarray(np.asarray(x, dtype=dtype))

    p0, n, u, v = (t[k].numpy() for k in ("quad_p0", "quad_n", "quad_u", "quad_v"))
    ustar, vstar = (d.numpy() for d in quad_duals(t))
    quads = array(np.concatenate([p0, n, ustar, vstar], axis=1).reshape(-1, 12).T)  # (12, Q): columns
    spheres = array(np.concatenate([t["sphere_center"].numpy(), t["sphere_radius"].numpy()[:, None]], 1))
    em = t["emitters"].numpy()
    area = t["quad_area"].numpy()[em]
    cdf = np.cumsum(area) / area.sum() if em.size else np.zeros(0)
    bvh = build_bvh(t)
    origin, forward, right, up, half = scene.camera.frame(t["origin_offset"])
    material = np.concatenate([t["quad_material"].numpy(), t["sphere_material"].numpy()])
    return CompiledScene(
        camera=array(torch.cat([origin, forward, right, up, torch.tensor([half])]).numpy()),
        shapes=(quads, int(p0.shape[0]), spheres.reshape(-1, 4)),
        bvh=(bvh.lo, bvh.hi, bvh.second, bvh.start, bvh.count, bvh.order),
        materials=(
            array(n.reshape(-1, 3)),
            array(material, np.int64),
            array(t["reflectance"].numpy()),
            array(t["emission"].numpy()),
            array(t["alpha"].numpy()),
        ),
        lights=(
            array(em, np.int64),
            array(cdf),
            array(p0.reshape(-1, 3)),
            array(u.reshape(-1, 3)),
            array(v.reshape(-1, 3)),
            float(t["emitter_area"]) or 1.0,
        ),
        scale=float(t["scale"]),
    )
