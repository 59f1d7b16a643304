"""The rough conductor: a GGX microfacet BRDF with a Fresnel factor of one (Mitsuba 3's
``roughconductor`` with ``material="none"``, ``distribution="ggx"``), scaled by a
reflectance R, on both sides of a surface, in the local frame (t, b, n) of the shading
normal on the side the light arrives from (w.z = cos theta).

With h the half vector of wi and wo and alpha the roughness (Walter et al. 2007,
"Microfacet models for refraction through rough surfaces", eqs. 33-34; Heitz 2014,
"Understanding the masking-shadowing function", eqs. 43 and 72):

* D(h) = 1 / (pi alpha^2 (h_x^2 / alpha^2 + h_y^2 / alpha^2 + h_z^2)^2)
* G1(w) = 2 / (1 + sqrt(1 + alpha^2 (w_x^2 + w_y^2) / w_z^2)) (Smith, uncorrelated:
  G = G1(wi) G1(wo), as Mitsuba 3)
* f(wi, wo) cos theta_o = R D(h) G1(wi) G1(wo) / (4 cos theta_i)

Directions are drawn by sampling the visible normals of wi (Heitz 2018, "Sampling the
GGX distribution of visible normals", JCGT 7(4), listing 1) and reflecting wi about
them, so p(wo) = D_wi(h) / (4 wo . h) = D(h) G1(wi) / (4 cos theta_i) and the sample's
weight f cos / p is R G1(wo) (0 for a reflection below the surface). ``microfacet_numba``
is the compiled core's twin on scalars.
"""

from __future__ import annotations

import math

import torch


def ggx_d(h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """GGX normal distribution D(h) of unit local half vectors h (N, 3), h_z > 0."""
    a2 = alpha * alpha
    s = (h[:, 0] ** 2 + h[:, 1] ** 2) / a2 + h[:, 2] ** 2
    return torch.where(h[:, 2] > 0, 1.0 / (math.pi * a2 * s * s), torch.zeros_like(s))


def smith_g1(w: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Smith's masking G1(w) of GGX for local directions w (N, 3); 0 below the surface."""
    z2 = (w[:, 2] ** 2).clamp(min=1e-300)
    tan2 = (w[:, 0] ** 2 + w[:, 1] ** 2) / z2
    g = 2.0 / (1.0 + torch.sqrt(1.0 + alpha * alpha * tan2))
    return torch.where(w[:, 2] > 0, g, torch.zeros_like(g))


def sample_visible_normal(wi: torch.Tensor, alpha: torch.Tensor, u0: torch.Tensor, u1: torch.Tensor):
    """Microfacet normals h (N, 3) with density D_wi(h) = G1(wi) max(0, wi . h) D(h) / wi_z
    (Heitz 2018, listing 1: stretch wi, a point on the projected hemisphere, unstretch)."""
    v = torch.stack([alpha * wi[:, 0], alpha * wi[:, 1], wi[:, 2]], 1)
    v = v / torch.linalg.norm(v, dim=1, keepdim=True)
    lensq = v[:, 0] ** 2 + v[:, 1] ** 2
    inv = torch.rsqrt(lensq.clamp(min=1e-300))
    has = lensq > 0
    t1 = torch.stack(
        [
            torch.where(has, -v[:, 1] * inv, torch.ones_like(lensq)),
            torch.where(has, v[:, 0] * inv, torch.zeros_like(lensq)),
            torch.zeros_like(lensq),
        ],
        1,
    )
    t2 = torch.linalg.cross(v, t1)
    r, phi = torch.sqrt(u0), 2 * math.pi * u1
    p1, p2 = r * torch.cos(phi), r * torch.sin(phi)
    s = 0.5 * (1 + v[:, 2])
    p2 = (1 - s) * torch.sqrt((1 - p1 * p1).clamp(min=0)) + s * p2
    p3 = torch.sqrt((1 - p1 * p1 - p2 * p2).clamp(min=0))
    nh = p1[:, None] * t1 + p2[:, None] * t2 + p3[:, None] * v
    h = torch.stack([alpha * nh[:, 0], alpha * nh[:, 1], nh[:, 2].clamp(min=0)], 1)
    return h / torch.linalg.norm(h, dim=1, keepdim=True)


def conductor_pdf(wi: torch.Tensor, wo: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Solid-angle density D(h) G1(wi) / (4 wi_z) of ``conductor_sample``'s wo; 0 below."""
    h = wi + wo
    h = h / torch.linalg.norm(h, dim=1, keepdim=True).clamp(min=1e-300)
    p = ggx_d(h, alpha) * smith_g1(wi, alpha) / (4 * wi[:, 2].clamp(min=1e-300))
    return torch.where((wi[:, 2] > 0) & (wo[:, 2] > 0), p, torch.zeros_like(p))


def conductor_eval(wi: torch.Tensor, wo: torch.Tensor, alpha: torch.Tensor):
    """(f cos theta_o / R, pdf) of local wi, wo (N, 3): D G1(wi) G1(wo) / (4 wi_z), and
    ``conductor_pdf``; both 0 where either direction lies below the surface."""
    pdf = conductor_pdf(wi, wo, alpha)
    return pdf * smith_g1(wo, alpha), pdf


def conductor_sample(wi: torch.Tensor, alpha: torch.Tensor, u0: torch.Tensor, u1: torch.Tensor):
    """(wo (N, 3), pdf, weight f cos / (R p) = G1(wo)) from the visible normals of wi."""
    h = sample_visible_normal(wi, alpha, u0, u1)
    wo = 2 * (wi * h).sum(1, keepdim=True) * h - wi
    return wo, conductor_pdf(wi, wo, alpha), smith_g1(wo, alpha)
