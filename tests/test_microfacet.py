"""The rough conductor (GGX): closed forms, sampling against its pdf, the compiled twin,
hard directions, both cores on glossy scenes, and Mitsuba 3's roughconductor (optional)."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from rendering.driver import RenderSettings, render
from rendering.scene.builtin import builtin_scene
from rendering.scene.description import SceneError, scene_from_dict
from rendering.tracer import microfacet as mf
from rendering.tracer import microfacet_numba as mk


def local(theta: float, phi: float = 0.3) -> torch.Tensor:
    return torch.tensor(
        [[math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)]],
        dtype=torch.float64,
    )


def sphere_grid(n_theta: int = 3000, n_phi: int = 600):
    """Midpoint quadrature of the unit sphere: (directions (N, 3), solid angles (N,))."""
    theta = (torch.arange(n_theta, dtype=torch.float64) + 0.5) * math.pi / n_theta
    phi = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * 2 * math.pi / n_phi
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    w = torch.stack([torch.sin(t) * torch.cos(p), torch.sin(t) * torch.sin(p), torch.cos(t)], -1).reshape(
        -1, 3
    )
    return w, (torch.sin(t) * (math.pi / n_theta) * (2 * math.pi / n_phi)).reshape(-1)


@pytest.mark.parametrize("alpha", [0.1, 0.3, 1.0])
def test_ggx_normals_project_to_one_and_the_weak_white_furnace_holds(alpha):
    """int D(h) cos(theta_h) dh = 1, and the weak white furnace (Heitz 2014, sec. 5.4;
    Heitz 2018, "Sampling the GGX distribution of visible normals", eq. 1 via the
    reflection's Jacobian 1 / (4 wo . h)): int D(h) G1(wi) / (4 wi_z) dwo = 1 over the
    sphere of wo, for every wi."""
    w, dw = sphere_grid()
    a = torch.full((w.shape[0],), alpha, dtype=torch.float64)
    upper = w[:, 2] > 0
    assert float((mf.ggx_d(w, a) * w[:, 2].clamp(min=0) * dw)[upper].sum()) == pytest.approx(1, abs=1e-3)
    for theta in (0.0, 0.7, 1.3):
        wi = local(theta).expand_as(w)
        h = wi + w
        h = h / h.norm(dim=1, keepdim=True)
        integrand = mf.ggx_d(h, a) * mf.smith_g1(wi, a) / (4 * wi[:, 2])
        assert float((integrand * dw).sum()) == pytest.approx(1, abs=1e-3), theta


@pytest.mark.parametrize("alpha, theta", [(0.05, 0.2), (0.2, 0.0), (0.2, 1.2), (0.7, 0.8)])
def test_visible_normal_sampling_follows_its_pdf_chi_square(alpha, theta):
    """Directions drawn by ``conductor_sample`` against ``conductor_pdf`` integrated over
    (cos theta, phi) bins of the hemisphere (Mitsuba 3's chi2 test: bins expecting fewer
    than 5 samples pooled); what falls below the surface has its own bin."""
    n, n_z, n_phi = 200_000, 40, 80
    g = torch.Generator().manual_seed(7)
    u = torch.rand(n, 2, generator=g, dtype=torch.float64)
    a = torch.full((n,), alpha, dtype=torch.float64)
    wi = local(theta).expand(n, 3)
    wo, pdf, weight = mf.conductor_sample(wi, a, u[:, 0], u[:, 1])
    assert torch.allclose(wo.norm(dim=1), torch.ones(n, dtype=torch.float64))
    above = wo[:, 2] > 0
    zb = (wo[above, 2] * n_z).long().clamp(max=n_z - 1)
    pb = ((torch.atan2(wo[above, 1], wo[above, 0]) % (2 * math.pi)) / (2 * math.pi) * n_phi).long() % n_phi
    counts = torch.bincount(zb * n_phi + pb, minlength=n_z * n_phi).double()
    # the expected mass of each bin: a 12 x 12 midpoint rule inside it (dw = dz dphi)
    sub = 12
    z = (torch.arange(n_z * sub, dtype=torch.float64) + 0.5) / (n_z * sub)
    phi = (torch.arange(n_phi * sub, dtype=torch.float64) + 0.5) / (n_phi * sub) * 2 * math.pi
    zz, pp = torch.meshgrid(z, phi, indexing="ij")
    r = torch.sqrt(1 - zz**2)
    grid = torch.stack([r * torch.cos(pp), r * torch.sin(pp), zz], -1).reshape(-1, 3)
    p = mf.conductor_pdf(
        local(theta).expand_as(grid), grid, torch.full((grid.shape[0],), alpha, dtype=torch.float64)
    )
    cell = (1 / (n_z * sub)) * (2 * math.pi / (n_phi * sub))
    expected = (p.reshape(n_z, sub, n_phi, sub) * cell).sum((1, 3)).reshape(-1) * n
    expected = torch.cat([expected, (n - expected.sum()).clamp(min=0).reshape(1)])
    counts = torch.cat([counts, torch.tensor([float((~above).sum())], dtype=torch.float64)])
    order = torch.argsort(expected)
    small = expected[order].cumsum(0) < 5  # pool the smallest bins into one of >= 5
    pooled_e = torch.cat([expected[order][small].sum().reshape(1), expected[order][~small]])
    pooled_c = torch.cat([counts[order][small].sum().reshape(1), counts[order][~small]])
    keep = pooled_e > 0
    assert float(pooled_e.sum()) == pytest.approx(n, rel=2e-3)  # the pdf integrates to one
    result = stats.chisquare(
        pooled_c[keep].numpy(), (pooled_e[keep] * pooled_c.sum() / pooled_e.sum()).numpy()
    )
    assert result.pvalue > 0.01, result
    # the weight f cos / (R p) = G1(wo) of every sample, and the pdf of its own direction
    h = (wi + wo) / (wi + wo).norm(dim=1, keepdim=True)
    assert torch.allclose(pdf[above], (mf.ggx_d(h, a) * mf.smith_g1(wi, a) / (4 * wi[:, 2]))[above])
    assert torch.allclose(weight, mf.smith_g1(wo, a))


@pytest.mark.parametrize("alpha", [0.1, 0.4])
def test_sampled_albedo_equals_the_integral_of_f_cos(alpha):
    """E[f cos / p] over ``conductor_sample`` equals int f cos dwo by quadrature: the
    sampler's weight and the BRDF the NEE evaluates are one function."""
    w, dw = sphere_grid()
    a = torch.full((w.shape[0],), alpha, dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    for theta in (0.1, 1.0, 1.45):
        f_cos, _ = mf.conductor_eval(local(theta).expand_as(w), w, a)
        albedo = float((f_cos * dw).sum())
        u = torch.rand(400_000, 2, generator=g, dtype=torch.float64)
        n_a = torch.full((u.shape[0],), alpha, dtype=torch.float64)
        _, _, weight = mf.conductor_sample(local(theta).expand(u.shape[0], 3), n_a, u[:, 0], u[:, 1])
        se = float(weight.std()) / math.sqrt(u.shape[0])
        assert float(weight.mean()) == pytest.approx(albedo, abs=4 * se + 1e-4), theta
        assert 0 < albedo <= 1


def test_compiled_twin_equals_the_torch_functions():
    g = torch.Generator().manual_seed(11)
    n = 300
    wi = torch.randn(n, 3, generator=g, dtype=torch.float64)
    wi[:, 2] = wi[:, 2].abs() + 1e-3
    wi = wi / wi.norm(dim=1, keepdim=True)
    wi[0] = torch.tensor([0.0, 0.0, 1.0])  # normal incidence: the tangent frame's special case
    alpha = torch.rand(n, generator=g, dtype=torch.float64) * 0.99 + 0.01
    u = torch.rand(n, 2, generator=g, dtype=torch.float64)
    wo, pdf, weight = mf.conductor_sample(wi, alpha, u[:, 0], u[:, 1])
    f_cos, pdf_eval = mf.conductor_eval(wi, wo, alpha)
    for k in range(n):
        ox, oy, oz, p, wgt = mk.conductor_sample(*wi[k].tolist(), float(alpha[k]), *u[k].tolist())
        np.testing.assert_allclose(
            [ox, oy, oz, p, wgt], [*wo[k].tolist(), float(pdf[k]), float(weight[k])], rtol=1e-9, atol=1e-12
        )
        pk = mk.conductor_pdf(*wi[k].tolist(), *wo[k].tolist(), float(alpha[k]))
        assert pk == pytest.approx(float(pdf_eval[k]), rel=1e-9, abs=1e-12)
        assert pk * mk.smith_g1(*wo[k].tolist(), float(alpha[k])) == pytest.approx(
            float(f_cos[k]), rel=1e-9, abs=1e-12
        )


def test_hard_directions_give_finite_values():
    """Grazing incidence (cos 1e-12), exact normal incidence, the roughness bounds and a
    direction below the surface: finite samples, pdfs >= 0, weights in [0, 1]."""
    cases = [(local(math.pi / 2 - 1e-12), a) for a in (0.01, 1.0)] + [(local(0.0), a) for a in (0.01, 1.0)]
    u = torch.tensor([[0.0, 0.0], [1 - 1e-16, 0.5], [0.5, 1 - 1e-16], [1e-300, 0.25]], dtype=torch.float64)
    for wi, alpha in cases:
        a = torch.full((u.shape[0],), alpha, dtype=torch.float64)
        wo, pdf, weight = mf.conductor_sample(wi.expand(u.shape[0], 3), a, u[:, 0], u[:, 1])
        assert torch.isfinite(wo).all() and torch.isfinite(pdf).all() and (pdf >= 0).all()
        assert ((weight >= 0) & (weight <= 1)).all()
        for k in range(u.shape[0]):
            got = mk.conductor_sample(*wi[0].tolist(), alpha, *u[k].tolist())
            assert all(math.isfinite(x) for x in got) and got[3] >= 0
    below = torch.tensor([[0.3, 0.0, -0.95]], dtype=torch.float64)
    a1 = torch.tensor([0.3], dtype=torch.float64)
    assert float(mf.conductor_eval(local(0.4), below, a1)[0]) == 0.0
    assert mk.conductor_pdf(*local(0.4)[0].tolist(), *below[0].tolist(), 0.3) == 0.0


def glossy_sphere_scene() -> dict:
    """The Cornell box with a rough metal sphere and a varnish-like floor (both GGX)."""
    import copy

    from rendering.scene.builtin import CORNELL_BOX

    d = copy.deepcopy(CORNELL_BOX)
    d["materials"]["metal"] = {"reflectance": [0.9, 0.8, 0.6], "bsdf": "roughconductor", "alpha": 0.15}
    d["materials"]["floor"] = {"reflectance": [0.8, 0.8, 0.8], "bsdf": "roughconductor", "alpha": 0.4}
    d["shapes"][0] = dict(d["shapes"][0], material="floor")
    d["shapes"].append({"type": "sphere", "center": [-0.4, -0.6, 0.3], "radius": 0.35, "material": "metal"})
    return d


@pytest.mark.parametrize("strategy", ["mis", "nee", "bsdf"])
def test_both_cores_render_the_same_glossy_image(strategy):
    scene = scene_from_dict(glossy_sphere_scene())
    settings = RenderSettings(width=20, height=14, spp=6, max_depth=5, strategy=strategy, seed=5)
    fast = render(scene, settings)
    slow = render(scene, RenderSettings(**{**settings.__dict__, "core": "torch"}))
    assert fast.stats["core"] == "numba" and slow.stats["core"] == "torch"
    # the same paths; the torch core's float32 quad hits move a point by ~1e-7, which a
    # GGX lobe of alpha 0.15 turns into up to ~1e-4 of a pixel (1 pixel in 840, measured)
    torch.testing.assert_close(fast.image, slow.image, atol=1e-4, rtol=1e-4)
    assert float((fast.image - slow.image).abs().max()) < 1e-3 * float(fast.image.max())
    assert torch.isfinite(fast.image).all() and fast.image.mean() > 0


def test_mis_strategies_agree_on_a_glossy_scene():
    """MIS, NEE alone and BSDF sampling alone estimate one image: the conductor's pdf in
    both MIS weights and its f in the NEE are consistent (mean within 2 %)."""
    scene = scene_from_dict(glossy_sphere_scene())
    means = {
        s: float(
            render(
                scene, RenderSettings(width=16, height=16, spp=512, max_depth=4, strategy=s, seed=1)
            ).image.mean()
        )
        for s in ("mis", "nee", "bsdf")
    }
    assert means["nee"] == pytest.approx(means["mis"], rel=0.02)
    assert means["bsdf"] == pytest.approx(means["mis"], rel=0.02)


def test_glossy_materials_are_validated():
    base = {"reflectance": [0.5, 0.5, 0.5], "bsdf": "roughconductor"}
    for bad, match in (
        ({**base, "alpha": 0.0}, "alpha 0.0"),
        ({**base, "alpha": 2.0}, "alpha 2.0"),
        ({**base, "alpha": "rough"}, "alpha 'rough'"),
        ({**base, "bsdf": "plastic", "alpha": 0.2}, "bsdf 'plastic'"),
        ({"reflectance": [0.5, 0.5, 0.5], "alpha": 0.2}, 'add "bsdf": "roughconductor"'),
    ):
        d = {
            "materials": {"m": bad},
            "shapes": [
                {"type": "rectangle", "to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "material": "m"}
            ],
        }
        with pytest.raises(SceneError, match=match):
            scene_from_dict(d)


def test_door_glossy_matches_mitsuba_roughconductor():
    """Mitsuba 3's image of the exported door-glossy scene (twosided roughconductor,
    material none, GGX, visible normals) against ours: the means within 1 % (noise at
    32 x 32 x 4096 samples: about 0.2 %). Skipped without mitsuba."""
    from rendering.bench import mitsuba_peer

    if not mitsuba_peer.available():
        pytest.skip("mitsuba (LLVM variant) not installed")
    scene = builtin_scene("door-glossy")
    size, spp = 32, 4096
    ours = render(scene, RenderSettings(width=size, height=size, spp=spp, max_depth=5, seed=3)).image.numpy()
    theirs, _, taken, _ = mitsuba_peer.render_scene(scene, size, spp, 5, seed=3)
    assert taken == spp
    assert abs(theirs.mean() / ours.mean() - 1) < 0.01
    pool = lambda x: x.reshape(size // 4, 4, size // 4, 4, 3).mean(axis=(1, 3))  # noqa: E731
    assert np.mean(np.abs(pool(ours) - pool(theirs))) < 0.05 * np.mean(ours)
