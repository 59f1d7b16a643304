"""Sample / pdf pairs of the tracer's two strategies: cosine-weighted BSDF sampling and
emitter area sampling, each with the solid-angle pdf the MIS weights compare.

* Cosine-weighted hemisphere (Malley's method: a uniform point on the unit disk lifted
  to the hemisphere): w = (r cos phi, r sin phi, sqrt(1 - r^2)) with r = sqrt(u0),
  phi = 2 pi u1 in the frame (t, b, n) of ``orthonormal_basis``; p(w) = cos(theta) / pi.
* Emitters: a quad chosen with probability proportional to its area (one u picks the
  quad in the area CDF and, rescaled within its interval, the first coordinate on it),
  a uniform point on it: p_area = 1 / A (A: total emitting area); as a solid-angle
  density at distance d and cosine cos_y on the light, p = d^2 / (A cos_y) (Veach
  1997, eq. 8.10).
"""

from __future__ import annotations

import math

import torch


def orthonormal_basis(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) tangents t, b with (t, b, n) orthonormal (Duff et al., JCGT 2017)."""
    sign = torch.where(n[:, 2] >= 0, 1.0, -1.0).to(n.dtype)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = torch.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], dim=1)
    bt = torch.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], dim=1)
    return t, bt


def to_world(local: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Local directions (N, 3) in the frame (t, b, n) of each normal, in world space."""
    t, b = orthonormal_basis(n)
    return local[:, :1] * t + local[:, 1:2] * b + local[:, 2:3] * n


def cosine_local(u0: torch.Tensor, u1: torch.Tensor) -> torch.Tensor:
    """(N, 3) cosine-weighted directions about +z from two uniforms (z = cos theta)."""
    r, phi = torch.sqrt(u0), 2 * math.pi * u1
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.sqrt(torch.clamp(1 - u0, min=0))], 1)


def cosine_hemisphere_pdf(w: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Solid-angle pdf max(0, w . n) / pi of cosine-weighted directions (N, 3) about normals n."""
    return (w * n).sum(dim=1).clamp(min=0) / math.pi


def sample_cosine_hemisphere(u: torch.Tensor, n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Directions around unit normals n with pdf cos(theta) / pi; returns (w (N, 3), pdf (N,))."""
    local = cosine_local(u[:, 0], u[:, 1])
    return to_world(local, n), local[:, 2] / math.pi


def sample_emitters(packed, u2: torch.Tensor, u3: torch.Tensor):
    """Points on the emitters by area: (y (N, 3), n_y (N, 3), material (N,), p_area = 1 / A)."""
    em = packed["emitters"]
    area = packed["quad_area"].double()[em]
    total = float(area.sum())
    cdf = torch.cumsum(area, 0) / total
    pick = torch.searchsorted(cdf, u2.contiguous(), right=True).clamp(max=len(em) - 1)
    lo = torch.where(pick > 0, cdf[(pick - 1).clamp(min=0)], torch.zeros_like(u2))
    v = ((u2 - lo) / (cdf[pick] - lo)).clamp(0, 1)  # reuse u2 inside the chosen interval
    q = em[pick]
    y = (
        packed["quad_p0"].double()[q]
        + v[:, None] * packed["quad_u"].double()[q]
        + u3[:, None] * packed["quad_v"].double()[q]
    )
    return y, packed["quad_n"].double()[q], packed["quad_material"][q], 1.0 / total


def emitter_pdf(packed, distance: torch.Tensor, cos_light: torch.Tensor) -> torch.Tensor:
    """Solid-angle density d^2 / (A |cos_y|) of emitter sampling, for a point at ``distance``
    seen under ``cos_light`` on the light (|cos_y| floored at 1e-12)."""
    return distance * distance / (cos_light.abs().clamp(min=1e-12) * float(packed["emitter_area"]))
