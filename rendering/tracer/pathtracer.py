"""The torch core: a wavefront path tracer for Lambertian scenes with one-sided area
emitters, the reference every test of the compiled core (``rendering.tracer.pathtracer_numba``) compares with.

Every vertex x of a camera path adds (Kajiya 1986; Veach 1997, ch. 9):
* emission Le(x, -w) seen by the previous BSDF-sampled direction, weighted by the
  power heuristic w_bsdf = p_bsdf^2 / (p_bsdf^2 + p_light^2) (``mis``), by 1
  (``bsdf``), or by 0 after the camera vertex (``nee``, which finds light only by
  next-event estimation);
* next-event estimation: a point y on the emitters, chosen with probability
  proportional to area (p_area = 1 / A), a shadow ray, and
  beta (rho / pi) Le cos_x cos_y / |x - y|^2 / p_area, weighted by
  w_light = p_light^2 / (p_light^2 + p_bsdf^2) with the solid-angle densities
  p_light = p_area |x - y|^2 / cos_y and p_bsdf = cos_x / pi (``mis``), or by 1 (``nee``);
* cosine-weighted hemisphere sampling of the next direction (p = cos / pi), so the
  throughput beta is multiplied by rho; after ``rr_depth`` bounces Russian roulette
  continues with probability q = min(max_c beta_c, 0.95) and divides beta by q.

Rays are traced for a whole wavefront (chunk of camera samples) at once with masks
for the active paths. Ray origins move off surfaces by ``1e-4`` times the scene's
extent along the side of the normal they leave from.
"""

from __future__ import annotations

import math

import torch

# hashed draws (Russian roulette, points inside guide patches) stay out of the QMC dimensions
from mcnn.qmc import uniform_from_hash

from ..guiding.qlearning import cosine_from_square
from ..salts import SALT_GUIDE_PATCH, SALT_ROULETTE
from .directions import (
    emitter_pdf,
    orthonormal_basis,
    sample_cosine_hemisphere,
    sample_emitters,
    to_world,
)
from .intersect import intersect, occluded
from .microfacet import conductor_eval, conductor_sample


def camera_rays(camera, settings, pixel: torch.Tensor, u: torch.Tensor, offset=None):
    """(origins, unit directions) through jittered points of the given pixels of a ``Camera``;
    origins in the packed scene's frame (``offset``: the packed ``origin_offset``, subtracted)."""
    origin, forward, right, up, half = camera.frame(offset)
    aspect = settings.width / settings.height
    col, row = pixel % settings.width, pixel // settings.width
    x = (2 * (col.double() + u[:, 0]) / settings.width - 1) * half * aspect
    y = (1 - 2 * (row.double() + u[:, 1]) / settings.height) * half
    d = forward[None] + x[:, None] * right[None] + y[:, None] * up[None]
    return origin.expand_as(d).clone(), d / torch.linalg.norm(d, dim=1, keepdim=True)


def trace(packed_scene, settings, pixel: torch.Tensor, sample: torch.Tensor, sampler, guide=None) -> dict:
    """Radiance and statistics of one camera path per (pixel, sample) of a ``PackedScene``.

    With a ``guide`` (rendering.guiding.qlearning.QGuide) the next direction is drawn from
    beta p_guide + (1 - beta) cos / pi and that mixed pdf divides the estimate. Both MIS
    weights take the mixture's cosine part, (1 - beta) cos / pi, for the BSDF side:
    weights that sum to one over the strategies for every direction keep the estimate
    unbiased whatever function they are built from (Veach 1997, sec. 9.2.1), and this
    one needs no guide lookup for the NEE direction (measured 5-12 % of a guided pass,
    within +-5 % of the mixture's per-pass variance); the guides learn the light NEE does
    not find, so their own density towards an emitter is small. While the guide learns,
    every traced segment x -> y updates Q(x, w) with the target
    (rho_y / pi) (E_nee(y) + sum_k Q(y, w_k) C_k) once y's NEE sample and next direction
    are drawn, so y's direction and its pdf come from one Q. A segment that leaves the
    scene has target 0.
    """
    n = pixel.shape[0]
    packed = packed_scene.tensors
    eps = 1e-4 * packed["scale"]
    rho_of, le_of = packed["reflectance"].double(), packed["emission"].double()
    alpha_of = packed["alpha"].double()
    has_lights = packed["emitters"].numel() > 0
    u = sampler.get(pixel, sample, 0, 2)
    o, d = camera_rays(packed_scene.scene.camera, settings, pixel, u, packed["origin_offset"])
    beta = torch.ones(n, 3, dtype=torch.float64)  # path throughput
    L = torch.zeros(n, 3, dtype=torch.float64)  # radiance estimate
    pdf_bsdf = torch.ones(n, dtype=torch.float64)  # solid-angle pdf of the last sampled direction
    active = torch.ones(n, dtype=torch.bool)
    length = torch.zeros(n, dtype=torch.int64)
    albedo = torch.zeros(n, 3, dtype=torch.float64)
    normal = torch.zeros(n, 3, dtype=torch.float64)
    emission = torch.zeros(n, 3, dtype=torch.float64)  # the emission seen directly
    pending_cell = torch.full((n,), -1, dtype=torch.int64)  # guide entry the last segment updates
    pending_patch = torch.zeros(n, dtype=torch.int64)
    g_weight = torch.ones(n, dtype=torch.float64)  # product of the guide's cos / (pi p_mix)
    for depth in range(settings.max_depth + 1):
        idx = torch.nonzero(active).flatten()
        if idx.numel() == 0:
            break
        hit = intersect(packed, o[idx], d[idx], 0.0)
        alive = hit.found
        if guide is not None and depth > 0:  # the segments just traced: target 0 unless they hit
            seg_cell, seg_patch = pending_cell[idx], pending_patch[idx]
            seg_target = torch.zeros(idx.numel(), dtype=torch.float64)
        idx, t = idx[alive], hit.t[alive]
        ng, mat = hit.normal[alive], hit.material[alive]
        active[:] = False
        if idx.numel() == 0:
            if guide is not None and depth > 0:
                guide.update(seg_cell, seg_patch, seg_target)
            break
        length[idx] += 1 if depth > 0 else 0
        di = d[idx]
        cos_in = -(di * ng).sum(1)  # > 0: the ray hits the front side
        ns = torch.where((cos_in > 0)[:, None], ng, -ng)  # shading normal on the ray's side
        p = o[idx] + t[:, None] * di
        rho = rho_of[mat]
        alpha = alpha_of[mat]
        glossy = alpha > 0  # a rough conductor: sampled by its lobe, never by the guide
        # -- emission on the front side of an emitter, seen through the last direction
        le = le_of[mat] * (cos_in > 0)[:, None]
        if depth == 0 or settings.strategy == "bsdf":
            w = torch.ones_like(t)
        elif settings.strategy == "nee":
            w = torch.zeros_like(t)
        else:
            p_light = emitter_pdf(packed, t, cos_in)
            w = pdf_bsdf[idx] ** 2 / (pdf_bsdf[idx] ** 2 + p_light**2)
        L[idx] += beta[idx] * le * w[:, None]
        if depth == 0:
            albedo[idx], normal[idx], emission[idx] = rho, ns, le
        if guide is not None:
            cell = guide.cells(p, ns)
            if depth > 0:  # Q learns what NEE does not find: reflected light, or all of it for "bsdf"
                seg_target[alive] = guide.reflected_estimate(cell, rho.mean(1))
                if settings.strategy == "bsdf":
                    seg_target[alive] += le.mean(1)
        if depth == settings.max_depth:  # y's NEE is not traced: no target for the last segment
            break
        u = sampler.get(pixel[idx], sample[idx], depth + 1, 4)
        origin = p + eps * ns
        tan, bit = orthonormal_basis(ns)
        wi = -torch.stack([(di * tan).sum(1), (di * bit).sum(1), -cos_in.abs()], 1)  # local, towards x's past
        direct = torch.zeros(idx.numel(), dtype=torch.float64)  # (rho / pi) E_direct, mean of RGB
        # -- next-event estimation
        if settings.strategy != "bsdf" and has_lights:
            y, ny, lmat, p_area = sample_emitters(packed, u[:, 2], u[:, 3])
            to = y - origin
            dist = torch.linalg.norm(to, dim=1).clamp(
                min=1e-30 * packed["scale"]
            )  # a length: relative to the scene
            wl = to / dist[:, None]
            cos_x = (wl * ns).sum(1)
            cos_y = -(wl * ny).sum(1)
            ok = (cos_x > 0) & (cos_y > 0)
            if ok.any():
                k = torch.nonzero(ok).flatten()
                blocked = occluded(packed, origin[k], wl[k], dist[k], eps)
                k = k[~blocked]
                local = torch.stack([(wl[k] * tan[k]).sum(1), (wl[k] * bit[k]).sum(1), cos_x[k]], 1)
                f_cos, p_glossy = conductor_eval(wi[k], local, alpha[k].clamp(min=1e-2))
                f_cos = torch.where(glossy[k], f_cos, cos_x[k] / math.pi)  # f cos_x / rho
                geometry = f_cos * cos_y[k] / dist[k] ** 2
                reflected = rho[k] * le_of[lmat[k]] * (geometry / p_area)[:, None]
                contrib = beta[idx[k]] * reflected
                if guide is not None:
                    direct[k] = reflected.mean(1)
                if settings.strategy == "mis":
                    p_light = emitter_pdf(packed, dist[k], cos_y[k])
                    p_b = cos_x[k] / math.pi
                    if guide is not None:  # the mixture's cosine part (see the docstring)
                        p_b = (1 - guide.beta) * p_b
                    p_b = torch.where(glossy[k], p_glossy, p_b)
                    contrib = contrib * (p_light**2 / (p_light**2 + p_b**2))[:, None]
                L[idx[k]] += contrib
        # -- the next direction: cosine sampling, or the guide mixture
        if guide is None:
            wo, pdf = sample_cosine_hemisphere(u[:, :2], ns)
            b = beta[idx] * rho
            mis_pdf = pdf
        else:
            wo, pdf, patch = _sample_guided(guide, cell, ns, u, pixel[idx], sample[idx], settings.seed, depth)
            cos_o = (wo * ns).sum(1)
            mis_pdf = (1 - guide.beta) * cos_o / math.pi
            weight = torch.where(glossy, 1.0, cos_o / math.pi / pdf.clamp(min=1e-300))
            b = beta[idx] * rho * weight[:, None]
            g_weight[idx] *= weight
            pending_cell[idx], pending_patch[idx] = torch.where(glossy, -1, cell), patch
            if depth > 0:  # after this vertex's direction and pdf are taken from one Q
                seg_target[alive] += direct
                guide.update(seg_cell, seg_patch, seg_target)
        if glossy.any():  # the conductor's visible normals, weight f cos / p = rho G1(wo)
            wo_g, pdf_g, weight_g = conductor_sample(wi[glossy], alpha[glossy], u[glossy, 0], u[glossy, 1])
            wo[glossy], pdf[glossy], mis_pdf[glossy] = to_world(wo_g, ns[glossy]), pdf_g, pdf_g
            b[glossy] = beta[idx[glossy]] * rho[glossy] * weight_g[:, None]
        keep = pdf > 0
        if depth + 1 >= settings.rr_depth:  # from the unguided throughput: the guide's weights divided out
            gw = g_weight[idx]
            q = torch.where(gw > 0, b.max(dim=1).values / gw.clamp(min=1e-300), 0.0).clamp(max=0.95)
            keep &= uniform_from_hash(settings.seed, pixel[idx], sample[idx], SALT_ROULETTE, depth) < q
            b = b / q.clamp(min=1e-12)[:, None]
        keep &= b.max(dim=1).values > 0
        idx, b, wo, mis_pdf, origin = idx[keep], b[keep], wo[keep], mis_pdf[keep], origin[keep]
        beta[idx], o[idx], d[idx], pdf_bsdf[idx] = b, origin, wo, mis_pdf
        active[idx] = True
    return {"L": L, "length": length, "albedo": albedo, "normal": normal, "emission": emission}


def _sample_guided(guide, cell, ns, u, pixel, sample, seed, depth):
    """Directions from beta p_guide + (1 - beta) cos / pi; returns (w, mixed pdf, patch)."""
    use_guide = u[:, 0] < guide.beta
    u0_guide = (u[:, 0] / guide.beta).clamp(max=1 - 1e-12)
    u0_cos = ((u[:, 0] - guide.beta) / max(1 - guide.beta, 1e-12)).clamp(0, 1 - 1e-12)
    u_inside = uniform_from_hash(seed, pixel, sample, SALT_GUIDE_PATCH, depth)
    local_g = guide.sample_local(cell, torch.stack([u0_guide, u[:, 1], u_inside], 1))
    local_c, square_c = cosine_from_square(torch.stack([u0_cos, u[:, 1]], 1))
    local = torch.where(use_guide[:, None], local_g, local_c)
    patch = torch.where(use_guide, guide.patch_of(local_g), guide.patch_of_square(square_c))
    pdf = guide.beta * guide.pdf_of_patch(cell, patch) + (1 - guide.beta) * local[:, 2] / math.pi
    return to_world(local, ns), pdf, patch
