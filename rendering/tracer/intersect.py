"""Ray intersection with the packed scene (quads and spheres), batched over rays.

For a quad p0 + a u + b v with unit normal n, the plane hit is
t = ((p0 - o) . n) / (d . n), and (a, b) = ((p - p0) . u*, (p - p0) . v*) with the
dual vectors u* = (v x n) / (u . (v x n)), v* = (n x u) / (v . (n x u)); the hit
counts for 0 <= a, b <= 1 (edges and corners included), tested in float32 as
a (1 - a) >= 0 and b (1 - b) >= 0. A ray parallel to a plane divides by zero, and
its inf/NaN t fails the range test, so it misses. Spheres use the cancellation-free
quadratic (Press et al., Numerical Recipes, 5.6) in float64. The nearest hit in
(t_min, t_max) over all shapes wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Hit:
    """Nearest hits of N rays; ``shape`` is -1 where a ray hits nothing."""

    t: torch.Tensor  # (N,) distance along the (unit) direction, inf on a miss
    shape: torch.Tensor  # (N,) int64 quad index, or Q + sphere index, or -1
    normal: torch.Tensor  # (N, 3) geometric unit normal as stored (not flipped to the ray)
    material: torch.Tensor  # (N,) int64 material index (-1 on a miss)

    @property
    def found(self) -> torch.Tensor:
        return self.shape >= 0


def quad_duals(packed: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q, 3) float64 dual vectors u* = (v x n) / (u . (v x n)), v* = (n x u) / (v . (n x u)):
    (p - p0) . u* and (p - p0) . v* are a point's coordinates (a, b) on its quad."""
    u, v, n = packed["quad_u"].double(), packed["quad_v"].double(), packed["quad_n"].double()
    vn, nu = torch.linalg.cross(v, n), torch.linalg.cross(n, u)
    return vn / (u * vn).sum(-1, keepdim=True), nu / (v * nu).sum(-1, keepdim=True)


def add_quad_frames(packed: dict) -> dict:
    """Add the projections every quad test needs to a packed scene (once, before tracing).

    ``quad_frame`` (3Q, 3) stacks n, u* and v* per quad, with the dual vectors
    u* = (v x n) / (u . (v x n)), v* = (n x u) / (v . (n x u)); ``quad_frame_p0``
    (3Q,) holds p0 . n, p0 . u*, p0 . v*. Both float32, as the test runs.
    """
    ustar, vstar = quad_duals(packed)
    frame = torch.cat([packed["quad_n"].double(), ustar, vstar])  # (3Q, 3)
    packed["quad_frame"] = frame.float()
    packed["quad_frame_p0"] = (frame * packed["quad_p0"].double().repeat(3, 1)).sum(-1).float()
    return packed


def _quad_t(packed, o, d, t_min, t_max):
    """(N, Q) hit distances (inf where missed), computed in float32.

    float32 keeps t to ~1e-7 relative, far below the 1e-4 ray offsets; a ray parallel
    to a plane divides by zero, and its inf/NaN t fails the range test.
    """
    q = packed["quad_p0"].shape[0]
    po = torch.addmm(-packed["quad_frame_p0"], o.float(), packed["quad_frame"].T)  # (o - p0) . {n, u*, v*}
    pd = d.float() @ packed["quad_frame"].T  # (N, 3Q): d . {n, u*, v*}
    t = -po[:, :q] / pd[:, :q]
    a = po[:, q : 2 * q] + t * pd[:, q : 2 * q]
    b = po[:, 2 * q :] + t * pd[:, 2 * q :]
    ok = (t > t_min.float()) & (t < t_max.float()) & (a * (1 - a) >= 0) & (b * (1 - b) >= 0)
    return torch.where(ok, t, float("inf")).double()


def _sphere_t(packed, o, d, t_min, t_max):
    """(N, S) nearest hit distances of unit-direction rays with spheres."""
    c, r = packed["sphere_center"].double(), packed["sphere_radius"].double()
    oc = o[:, None, :] - c[None, :, :]  # (N, S, 3)
    b = (oc * d[:, None, :]).sum(-1)
    cc = (oc * oc).sum(-1) - r[None, :] ** 2
    disc = b * b - cc
    hit = disc >= 0
    sq = torch.sqrt(torch.clamp(disc, min=0))
    q = -(b + torch.copysign(sq, b))  # cancellation-free root
    t0 = torch.where(q != 0, cc / torch.where(q != 0, q, torch.ones_like(q)), -b)
    t1 = q
    lo, hi = torch.minimum(t0, t1), torch.maximum(t0, t1)
    inf = torch.full_like(lo, float("inf"))
    t = torch.where((lo > t_min) & (lo < t_max), lo, torch.where((hi > t_min) & (hi < t_max), hi, inf))
    return torch.where(hit, t, inf)


def intersect(
    packed: dict,
    origins: torch.Tensor,
    directions: torch.Tensor,
    t_min: float | torch.Tensor = 0.0,
    t_max: float | torch.Tensor = float("inf"),
) -> Hit:
    """Nearest hit of rays o + t d, t in (t_min, t_max); ``directions`` must be unit length.

    ``packed`` is a scene packed by ``prepare`` (which adds the quad frames).
    """
    o, d = origins.double(), directions.double()
    t_min = torch.as_tensor(t_min, dtype=torch.float64).reshape(-1, 1)
    t_max = torch.as_tensor(t_max, dtype=torch.float64).reshape(-1, 1)
    parts = []
    if packed["quad_p0"].shape[0]:
        parts.append(_quad_t(packed, o, d, t_min, t_max))
    if packed["sphere_center"].shape[0]:
        parts.append(_sphere_t(packed, o, d, t_min, t_max))
    ts = torch.cat(parts, dim=1)  # (N, Q + S)
    t, shape = ts.min(dim=1)
    found = torch.isfinite(t)
    shape = torch.where(found, shape, torch.full_like(shape, -1))
    n_quads = packed["quad_p0"].shape[0]
    is_quad = found & (shape < n_quads)
    is_sphere = found & (shape >= n_quads)
    normal = torch.zeros_like(o)
    material = torch.full_like(shape, -1)
    if n_quads:
        qi = shape.clamp(0, n_quads - 1)
        normal = torch.where(is_quad[:, None], packed["quad_n"].double()[qi], normal)
        material = torch.where(is_quad, packed["quad_material"][qi], material)
    if packed["sphere_center"].shape[0]:
        si = (shape - n_quads).clamp(0, packed["sphere_center"].shape[0] - 1)
        p = o + t.clamp(max=1e30)[:, None] * d
        sn = (p - packed["sphere_center"].double()[si]) / packed["sphere_radius"].double()[si][:, None]
        normal = torch.where(is_sphere[:, None], sn, normal)
        material = torch.where(is_sphere, packed["sphere_material"][si], material)
    return Hit(t, shape, normal, material)


def occluded(
    packed: dict, origins: torch.Tensor, directions: torch.Tensor, distance: torch.Tensor, epsilon: float
) -> torch.Tensor:
    """(N,) bool: something lies on the segment (0, distance - epsilon) of each ray.

    The origins are already offset off their surface, so the segment starts at 0: a
    face meeting the surface at an inside edge, closer than epsilon, still blocks
    (starting at epsilon let light leak through such edges). It ends epsilon short of
    the light point, which must not occlude itself.
    """
    hit = intersect(packed, origins, directions, torch.zeros_like(distance), distance - epsilon)
    return hit.found
