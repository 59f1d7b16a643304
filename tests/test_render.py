import json
import math

import numpy as np
import pytest
import torch
from scipy import stats

from rendering.driver import RenderSettings, render
from rendering.image import read_exr, rel_mse, write_exr, write_png
from rendering.scene.builtin import CORNELL_BOX, FURNACE, builtin_scene
from rendering.scene.description import SceneError, scene_from_dict
from rendering.tracer.directions import cosine_hemisphere_pdf, sample_cosine_hemisphere
from rendering.tracer.intersect import intersect
from rendering.tracer.sampler import IndependentSampler, SobolSampler


@pytest.mark.parametrize("strategy", ["mis", "nee", "bsdf"])
@pytest.mark.parametrize("rr_depth", [3, 100])
def test_white_furnace(strategy, rr_depth):
    """Closed enclosure, albedo 0.5, Le = 1 everywhere: L = Le / (1 - rho) = 2."""
    spp = 64 if rr_depth > 40 else 1024  # Russian roulette is unbiased but adds variance
    r = render(
        builtin_scene("furnace"),
        RenderSettings(width=8, height=8, spp=spp, max_depth=40, rr_depth=rr_depth, strategy=strategy),
    )
    assert abs(float(r.image.mean()) - 2.0) < 0.02  # within 1 %


@pytest.mark.parametrize("max_depth", [0, 1, 2, 7])
def test_max_depth_counts_bounces(max_depth):
    """--max-depth d counts bounces after the camera ray (pbrt's convention): in the
    furnace (rho = 0.5, Le = 1 everywhere, no Russian roulette) it gives the d + 1 terms
    L = Le sum_{i<=d} rho^i = 2 (1 - 0.5^(d+1)). Mitsuba 3's max_depth m counts the
    camera segment too and gives m terms, so its max_depth d + 1 is our d."""
    expected = 2 * (1 - 0.5 ** (max_depth + 1))
    for strategy in ("mis", "bsdf"):
        settings = RenderSettings(
            width=4, height=4, spp=256, max_depth=max_depth, rr_depth=99, strategy=strategy
        )
        image = render(builtin_scene("furnace"), settings).image
        assert abs(float(image.mean()) - expected) < 0.01 * expected, (strategy, float(image.mean()))


def test_cosine_sampling_pdf_and_chi_square():
    g = torch.Generator().manual_seed(0)
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(200000, 3)
    w, pdf = sample_cosine_hemisphere(torch.rand(200000, 2, generator=g, dtype=torch.float64), n)
    torch.testing.assert_close(pdf, w[:, 2] / math.pi)
    assert (w[:, 2] >= 0).all()
    torch.testing.assert_close(torch.linalg.norm(w, dim=1), torch.ones(200000, dtype=torch.float64))
    torch.testing.assert_close(pdf, cosine_hemisphere_pdf(w, n))
    # cosine_hemisphere_pdf integrates to one over the sphere (midpoint rule in
    # (cos(theta), phi), d omega = d cos d phi), normals tilted off the axes
    k = 400
    mu = 2 * (torch.arange(k, dtype=torch.float64) + 0.5) / k - 1  # cos(theta) in (-1, 1)
    phi = 2 * math.pi * (torch.arange(k, dtype=torch.float64) + 0.5) / k
    mu, phi = (a.reshape(-1) for a in torch.meshgrid(mu, phi, indexing="ij"))
    s = torch.sqrt(1 - mu**2)
    dirs = torch.stack([s * torch.cos(phi), s * torch.sin(phi), mu], dim=1)
    for normal in ([0.0, 0.0, 1.0], [0.6, 0.0, -0.8], [0.48, 0.6, 0.64]):
        nn_ = torch.tensor([normal], dtype=torch.float64).expand_as(dirs)
        integral = float(cosine_hemisphere_pdf(dirs, nn_).sum() * (2 / k) * (2 * math.pi / k))
        assert abs(integral - 1.0) < 1e-4, (normal, integral)
    # chi-square of cos(theta) bins: P(cos < c) = c^2
    edges = np.linspace(0, 1, 21)
    counts, _ = np.histogram(w[:, 2].numpy(), edges)
    expected = len(w) * np.diff(edges**2)
    assert stats.chisquare(counts, expected).pvalue > 1e-3
    # and of phi
    phi = np.arctan2(w[:, 1].numpy(), w[:, 0].numpy())
    counts, _ = np.histogram(phi, np.linspace(-math.pi, math.pi, 17))
    assert stats.chisquare(counts).pvalue > 1e-3


def test_strategies_converge_to_the_same_image():
    scene = builtin_scene("cornell-box")
    images = {
        s: render(scene, RenderSettings(width=2, height=2, spp=65536, strategy=s, seed=3)).image
        for s in ("mis", "nee", "bsdf")
    }
    assert rel_mse(images["nee"], images["mis"]) < 1e-3
    # BSDF sampling alone is the noisy one: two independent BSDF-only renders of this 2x2
    # image differ by relMSE 2e-4..2e-3 (measured over 4 seeds); a bias would exceed 1e-2
    assert rel_mse(images["bsdf"], images["mis"]) < 4e-3


def test_samplers_agree_in_the_mean():
    # the directly seen light covers parts of a few pixels: with independent samples
    # its coverage is binomial noise of a few %, so average independent seeds
    scene = builtin_scene("cornell-box")

    def mean(s, seed):
        return float(
            render(
                scene,
                RenderSettings(
                    width=8,
                    height=8,
                    spp=1024,
                    sampler=s,
                    seed=seed,
                ),
            ).image.mean()
        )

    sobol = mean("sobol", 5)
    independent = np.mean([mean("independent", seed) for seed in (5, 6, 7)])
    assert abs(sobol - independent) / independent < 0.02


def test_determinism_and_chunking():
    scene = builtin_scene("cornell-box")
    for sampler in ("sobol", "independent"):
        a = render(scene, RenderSettings(width=16, height=16, spp=4, sampler=sampler, seed=7)).image
        b = render(
            scene, RenderSettings(width=16, height=16, spp=4, sampler=sampler, seed=7, wavefront=100)
        ).image
        c = render(scene, RenderSettings(width=16, height=16, spp=4, sampler=sampler, seed=8)).image
        assert torch.equal(a, b) and not torch.equal(a, c)


def test_image_orientation_red_left_ceiling_top():
    r = render(builtin_scene("cornell-box"), RenderSettings(width=32, height=32, spp=8))
    albedo = r.albedo.numpy()
    left, right = albedo[16, 1], albedo[16, -2]
    assert left[0] > left[1] and right[1] > right[0]  # red wall left, green wall right
    assert r.normal[1, 16, 1] < -0.9 and r.normal[-2, 16, 1] > 0.9  # ceiling on top, floor below


def test_occluded_scene_mostly_zero_contribution():
    r = render(builtin_scene("occluded"), RenderSettings(width=32, height=32, spp=64))
    assert r.stats["zero_contribution_fraction"] >= 0.8
    assert torch.isfinite(r.image).all() and float(r.image.mean()) > 0


def _packed(scene):
    from rendering.scene.packed import pack

    return pack(scene).tensors


def test_edges_corners_and_grazing_rays():
    packed = _packed(builtin_scene("cornell-box"))
    # straight down onto the floor's corner and edge (x = -1, z = 1) from inside
    o = torch.tensor([[-1.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.3, -1.0, 0.5]], dtype=torch.float64)
    d = torch.tensor([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    hit = intersect(packed, o, d, 1e-9)
    assert hit.found[0] and hit.found[1]
    assert torch.isfinite(hit.t).sum() >= 2
    # the third ray runs inside the floor's plane: no NaN, and it hits what a ray just
    # above the floor hits (the small box's side), not the floor it grazes
    assert not torch.isnan(hit.t).any() and not torch.isnan(hit.normal).any()
    above = intersect(packed, o[2:] + torch.tensor([0.0, 1e-3, 0.0], dtype=torch.float64), d[2:], 1e-9)
    assert hit.found[2] and int(hit.shape[2]) == int(above.shape[0]) != 0
    assert abs(float(hit.t[2] - above.t[0])) < 1e-6


def test_back_of_one_sided_light_emits_nothing():
    d = json.loads(json.dumps(CORNELL_BOX))
    d["shapes"] = [s for s in d["shapes"] if s.get("material") == "light"]
    d["camera"] = {"origin": [0, 1.5, 0.01], "target": [0, 0.99, 0.01], "up": [0, 0, -1], "vfov_degrees": 20}
    above = render(scene_from_dict(d), RenderSettings(width=4, height=4, spp=4))
    assert float(above.image.max()) == 0.0  # the light faces down, the camera looks at its back
    d["camera"] = {"origin": [0, 0.5, 0.01], "target": [0, 0.99, 0.01], "up": [0, 0, -1], "vfov_degrees": 20}
    below = render(scene_from_dict(d), RenderSettings(width=4, height=4, spp=4))
    assert float(below.image.min()) > 0.0


def test_no_self_intersection_and_camera_inside_a_box():
    packed = _packed(builtin_scene("cornell-box"))
    eps = 1e-4 * packed["scale"]
    o = torch.tensor([[0.0, -1.0 + eps, 0.0]], dtype=torch.float64)  # just above the floor
    hit = intersect(packed, o, torch.tensor([[0.6, 0.8, 0.0]], dtype=torch.float64), 0.0)
    assert hit.found and hit.t > 0.1  # leaves the floor, hits a wall, never the floor itself
    d = json.loads(json.dumps(CORNELL_BOX))
    d["camera"] = {"origin": [0.335, -0.7, 0.38], "target": [0.335, -0.7, -1], "up": [0, 1, 0]}
    r = render(scene_from_dict(d), RenderSettings(width=8, height=8, spp=4))
    assert torch.isfinite(r.image).all()  # inside a closed box the light cannot be seen
    assert float(r.image.max()) == 0.0


def test_sobol_sampler_stratifies_each_pixel():
    s = SobolSampler(3)
    for dim_set in (0, 2):
        u = s.get(torch.full((64,), 5), torch.arange(64), dim_set, 2)
        assert ((u > 0) & (u < 1)).all()
        for k in range(2):
            assert sorted((u[:, k] * 64).floor().long().tolist()) == list(range(64))
        cells = ((u[:, 0] * 8).floor() * 8 + (u[:, 1] * 8).floor()).long()
        assert cells.unique().numel() == 64  # a (0, 6, 2)-net: one point per 8x8 cell
    a = IndependentSampler(1).get(torch.arange(10), torch.zeros(10, dtype=torch.long), 0, 3)
    assert a.shape == (10, 3) and ((a >= 0) & (a < 1)).all()


@pytest.mark.parametrize(
    "shape,match",
    [
        (
            {"type": "rectangle", "to_world": [[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0]], "material": "w"},
            "singular",
        ),
        (
            {
                "type": "rectangle",
                "to_world": [[float("nan"), 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]],
                "material": "w",
            },
            "finite",
        ),
        ({"type": "sphere", "center": [0, 0, 0], "radius": -1, "material": "w"}, "radius"),
        ({"type": "cone", "material": "w"}, "expected type rectangle, cube or sphere"),
        ({"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "missing"}, "does not define"),
        (
            {"type": "sphere", "center": [0, 0, 0], "radius": "big", "material": "w"},
            "radius: expected a number",
        ),
        ({"type": "sphere", "centre": [0, 0, 0], "radius": 1, "material": "w"}, "unknown key.s. centre"),
        ({"type": "rectangle", "material": "w"}, "missing key.s. to_world"),
        ("a string", "expected type rectangle"),
    ],
)
def test_bad_scenes(shape, match):
    with pytest.raises(SceneError, match=match):
        scene_from_dict({"materials": {"w": {"reflectance": [0.5, 0.5, 0.5]}}, "shapes": [shape]})


def test_bad_materials():
    with pytest.raises(SceneError, match=r"emission .* must lie in \[0, "):
        scene_from_dict(
            {"materials": {"l": {"reflectance": [0.5] * 3, "emission": [-1, 0, 0]}}, "shapes": []}
        )
    with pytest.raises(SceneError, match=r"must lie in \[0, 1\]"):
        scene_from_dict({"materials": {"l": {"reflectance": [1.5, 0, 0]}}, "shapes": []})


def test_exr_png_and_cli(tmp_path, capsys):
    from rendering.cli import main

    img = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32) * 10
    write_exr(tmp_path / "a.exr", img)
    np.testing.assert_array_equal(read_exr(tmp_path / "a.exr"), img)
    assert write_png(tmp_path / "a.png", img).read_bytes()[:4] == b"\x89PNG"
    out = tmp_path / "out" / "cornell.exr"
    assert (
        main(
            [
                "render",
                "--scene",
                "cornell-box",
                "--spp",
                "2",
                "--width",
                "16",
                "--height",
                "12",
                "--sampler",
                "sobol",
                "--max-depth",
                "8",
                "--seed",
                "0",
                "--out",
                str(out),
                "--aovs",
                "--no-progress",
            ]
        )
        == 0
    )
    assert read_exr(out).shape == (12, 16, 3)
    assert (tmp_path / "out" / "cornell.albedo.exr").exists() and (tmp_path / "out" / "cornell.png").exists()
    assert read_exr(tmp_path / "out" / "cornell.emission.exr").shape == (12, 16, 3)
    variance = read_exr(tmp_path / "out" / "cornell.variance.exr")
    assert (
        variance.shape == (12, 16, 3)
        and (variance >= 0).all()
        and (variance[..., 0] == variance[..., 2]).all()
    )
    reflected = read_exr(tmp_path / "out" / "cornell.reflected-variance.exr")
    assert reflected.shape == (12, 16, 3) and (reflected >= 0).all()
    meta = json.loads((tmp_path / "out" / "cornell.json").read_text())
    for key in (
        "seconds",
        "spp",
        "samples_per_second",
        "rays_per_second",
        "zero_contribution_fraction",
        "mean_path_length",
    ):
        assert key in meta
    assert main(["render", "--scene", "nowhere", "--out", str(out)]) == 2
    assert "expected one of" in capsys.readouterr().err


@pytest.mark.parametrize("core", ["numba", "torch"])
def test_emission_aov_is_the_light_seen_directly(core):
    """The emission AOV is Le where every camera sample hits the light's front, 0 where none
    does, the coverage-weighted Le on the light's edge; and it is part of the image (the
    image is that plus reflected light, so image - emission >= 0)."""
    scene = builtin_scene("cornell-box")
    result = render(scene, RenderSettings(width=48, height=48, spp=8, seed=0, core=core))
    e, image = result.emission.numpy(), result.image.numpy()
    (le,) = [np.array(m.emission) for m in scene.materials.values() if max(m.emission) > 0]
    on = np.isclose(e, le, rtol=1e-6, atol=0).all(-1)  # (Le is float32 in the compiled scene)
    off = (e == 0).all(-1)
    assert on.sum() >= 4 and off.sum() > 48 * 48 * 0.8
    edge = ~on & ~off  # partly covered: a multiple of Le / 8
    np.testing.assert_allclose(e[edge] / le, np.round(e[edge] / le * 8) / 8, atol=1e-6)
    assert (image - e >= -1e-9).all()


def test_sobol_points_match_torch_sobol_engine():
    from rendering.tracer.sampler import sobol_int32

    ref = torch.quasirandom.SobolEngine(4, scramble=False).draw(1024, dtype=torch.float64)
    mine = torch.stack([sobol_int32(torch.arange(1024), d).double() / 2**32 for d in range(4)], 1)
    assert set(map(tuple, ref.tolist())) == set(map(tuple, mine.tolist()))  # Gray-code order aside


@pytest.mark.parametrize("strategy", ["mis", "nee", "bsdf"])
def test_sphere_under_a_uniform_sky_reflects_rho_times_le(strategy):
    """A diffuse sphere (albedo rho) in a closed box of black walls that emit Le: every
    direction above the convex sphere sees a wall, so it leaves L = rho Le exactly;
    pixels on the walls read Le. Spheres are traced, shaded and found by NEE."""
    d = json.loads(json.dumps(FURNACE))
    d["materials"] = {
        "sky": {"reflectance": [0, 0, 0], "emission": [1, 1, 1]},
        "ball": {"reflectance": [0.6, 0.3, 0.1]},
    }
    for shape in d["shapes"]:
        shape["material"] = "sky"
    d["shapes"].append({"type": "sphere", "center": [0, 0, -0.4], "radius": 0.3, "material": "ball"})
    image = render(
        scene_from_dict(d), RenderSettings(width=16, height=16, spp=64, strategy=strategy, seed=1)
    ).image
    center = image[6:10, 6:10].reshape(-1, 3)  # the sphere covers the image's middle
    corner = image[0, 0]
    torch.testing.assert_close(corner, torch.ones(3, dtype=image.dtype))
    torch.testing.assert_close(
        center.mean(0), torch.tensor([0.6, 0.3, 0.1], dtype=image.dtype), rtol=0.03, atol=0
    )


def _scaled_cornell_box(scale: float) -> dict:
    d = json.loads(json.dumps(CORNELL_BOX))
    for shape in d["shapes"]:
        shape["to_world"] = [[scale * v for v in row] for row in shape["to_world"][:3]]
    d["camera"]["origin"] = [scale * v for v in d["camera"]["origin"]]
    d["camera"]["target"] = [scale * v for v in d["camera"]["target"]]
    return d


@pytest.mark.parametrize("scale", [1e-20, 1e-6, 1e-4, 1e3, 1e6, 1e20])
def test_scaled_scenes_are_valid_and_render_the_same_image(scale):
    """Degeneracy tests are relative to each matrix's scale; radiance does not change with scale."""
    settings = RenderSettings(width=6, height=6, spp=64, seed=2)
    plain = render(scene_from_dict(_scaled_cornell_box(1.0)), settings).image
    scaled = render(scene_from_dict(_scaled_cornell_box(scale)), settings).image
    assert rel_mse(scaled, plain) < 1e-3
    flat = _scaled_cornell_box(scale)
    flat["shapes"][0]["to_world"][1] = [0.0, 0.0, 0.0, -scale]  # a rectangle squashed to a line
    with pytest.raises(SceneError, match="singular"):
        scene_from_dict(flat)


def test_no_exr_ever_holds_a_non_finite_pixel(tmp_path):
    image = np.ones((3, 4, 3), np.float64)
    image[1, 2, 0] = 1e39  # past float32's range
    with pytest.raises(
        ValueError, match=r"1 pixel\(s\) are not finite in float32 \(first at row 1, column 2\)"
    ):
        write_exr(tmp_path / "bad.exr", image)
    assert not (tmp_path / "bad.exr").exists()
    d = json.loads(json.dumps(CORNELL_BOX))
    d["materials"]["light"]["emission"] = [1e39, 1, 1]
    with pytest.raises(SceneError, match="emission .* must lie in"):
        scene_from_dict(d)


def test_rgba_exr_keeps_alpha_and_y_only_is_a_clear_error(tmp_path):
    import OpenEXR

    rgb = np.random.default_rng(0).random((5, 6, 3)).astype(np.float32)
    alpha = np.linspace(0, 1, 30, dtype=np.float32).reshape(5, 6)
    write_exr(tmp_path / "a.exr", rgb, alpha)
    np.testing.assert_array_equal(read_exr(tmp_path / "a.exr"), rgb)
    got_rgb, got_alpha = read_exr(tmp_path / "a.exr", with_alpha=True)
    np.testing.assert_array_equal(got_alpha, alpha)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"Y": alpha}) as f:
        f.write(str(tmp_path / "y.exr"))
    with pytest.raises(ValueError, match="channels Y, not RGB"):
        read_exr(tmp_path / "y.exr")


def test_scene_files_with_typos_or_that_are_not_files(tmp_path):
    d = json.loads(json.dumps(CORNELL_BOX))
    d["camera"]["fov"] = 40  # a typo must not fall back to the default silently
    with pytest.raises(SceneError, match="camera: unknown key.s. fov"):
        scene_from_dict(d)
    d = json.loads(json.dumps(CORNELL_BOX))
    d["materials"]["white"]["reflectence"] = [1, 1, 1]
    with pytest.raises(SceneError, match="unknown key.s. reflectence"):
        scene_from_dict(d)
    from rendering.scene.description import load_scene

    with pytest.raises(SceneError, match="not a file"):
        load_scene(tmp_path)
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(SceneError, match="not a text"):
        load_scene(tmp_path / "bin.json")


@pytest.mark.parametrize("shift", [1e3, 1e6])
def test_translated_scenes_render_the_same_image(shift):
    """Ray offsets follow the scene's size, in a frame centred on the scene: the Cornell box
    moved by (shift, shift, shift) renders the image of the box at the origin (it rendered
    black at 1e6 and 5.6 % too bright at 1e3 when offsets followed the largest coordinate)."""
    d = json.loads(json.dumps(CORNELL_BOX))
    for shape in d["shapes"]:
        for r in range(3):
            shape["to_world"][r][3] += shift
    for key in ("origin", "target"):
        d["camera"][key] = [c + shift for c in d["camera"][key]]
    settings = RenderSettings(width=6, height=6, spp=64, seed=2)
    plain = render(scene_from_dict(CORNELL_BOX), settings).image
    moved = render(scene_from_dict(d), settings).image
    assert float(moved.mean()) > 0
    assert abs(float(moved.mean() / plain.mean()) - 1) < 0.01
    assert rel_mse(moved, plain) < 1e-3


def test_no_light_leaks_into_a_closed_box_through_its_edges():
    """Camera inside a closed white box, the only light outside it: every pixel is exactly 0
    (shadow rays that started epsilon out skipped a face meeting the surface at an edge)."""
    d = json.loads(json.dumps(FURNACE))
    d["materials"] = {
        "white": {"reflectance": [0.8, 0.8, 0.8]},
        "light": {"reflectance": [0, 0, 0], "emission": [10, 10, 10]},
    }
    for shape in d["shapes"]:
        shape["material"] = "white"
    light = [[0.5, 0, 0, 0], [0, 0, -0.5, 1.5], [0, 0.5, 0, 0]]  # above the box, facing down onto it
    d["shapes"].append({"type": "rectangle", "to_world": light, "material": "light"})
    image = render(scene_from_dict(d), RenderSettings(width=32, height=32, spp=16, seed=0)).image
    assert float(image.max()) == 0.0


def test_a_rotated_scene_renders_the_same_image():
    """The Cornell box and its camera turned 90 degrees about y: the same picture."""
    rot = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]

    def turn(v):
        return [sum(rot[i][k] * v[k] for k in range(3)) for i in range(3)]

    d = json.loads(json.dumps(CORNELL_BOX))
    for shape in d["shapes"]:
        m = shape["to_world"]
        linear = [[sum(rot[i][k] * m[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
        shift = turn([m[0][3], m[1][3], m[2][3]])
        shape["to_world"] = [linear[i] + [shift[i]] for i in range(3)]
    for key in ("origin", "target", "up"):
        d["camera"][key] = turn(d["camera"].get(key, [0, 1, 0]))
    # sampled directions depend on each normal's frame, so the two images differ by noise:
    # two seeds of the unrotated box differ by relMSE 7e-4 at these settings (measured)
    settings = RenderSettings(width=6, height=6, spp=1024, seed=2)
    plain = render(scene_from_dict(CORNELL_BOX), settings).image
    turned = render(scene_from_dict(d), settings).image
    assert rel_mse(turned, plain) < 3e-3


def test_guiding_scenes_are_lit_only_indirectly():
    """uplight: the light faces the ceiling over a plate; door: the light is in the side room,
    on its ceiling, so the camera never sees it (no pixel is as bright as the emitter)."""
    from rendering.scene.builtin import builtin_scene

    for name, normal in (("uplight", (0.0, 1.0, 0.0)), ("door", (0.0, -1.0, 0.0))):
        scene = builtin_scene(name)
        lights = [q for q in scene.quads if scene.materials[q.material].emits]
        assert len(lights) == 1 and lights[0].normal == normal
        lit = render(scene, RenderSettings(width=16, height=16, spp=16, max_depth=4))
        assert float(lit.image.mean()) > 0 and bool(torch.isfinite(lit.image).all())
        emitted = max(scene.materials[lights[0].material].emission)
        assert float(lit.image.max()) < emitted


def test_time_budget_traces_passes_until_it_is_spent(tmp_path):
    from rendering.cli import main

    out = tmp_path / "budget.exr"
    assert (
        main(
            [
                "render",
                "--width",
                "16",
                "--height",
                "16",
                "--time-budget",
                "0.3",
                "--no-progress",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    stats = json.loads(out.with_suffix(".json").read_text())
    assert stats["passes"] == stats["spp"] >= 1 and stats["time_budget"] == 0.3
    assert 0.3 <= stats["seconds"] < 3.0
    assert main(["render", "--time-budget", "-1", "--out", str(tmp_path / "x.exr")]) == 2


def _iteration(samples: torch.Tensor) -> dict:
    """Film sums of an iteration from per-pass radiance samples (passes, pixels), grey, no
    light seen directly (the reflected films equal the radiance's)."""
    return {
        "L": samples.sum(0)[:, None].expand(-1, 3).clone(),
        "L2": (samples**2).sum(0),
        "R": samples.sum(0),
        "R2": (samples**2).sum(0),
        "passes": samples.shape[0],
    }


@pytest.mark.parametrize("core", ["numba", "torch"])
def test_variance_aov_is_the_variance_of_each_pixels_estimate(core):
    """The variance AOV predicts how far a pixel's estimate strays: over 24 independent
    renders (seeds) of 16 spp, its mean per pixel matches the empirical variance of the
    renders' mean-of-RGB radiance: the median over pixels of predicted / empirical is
    within 20 % of 1 (the median, as a sum over pixels is ruled by the rare bright paths
    of a heavy tail: 1.33 with 24 renders, 0.92 with 96); 1 spp writes the second moment."""
    scene = builtin_scene("cornell-box")
    runs = [
        render(scene, RenderSettings(width=12, height=12, spp=16, seed=s, sampler="independent", core=core))
        for s in range(24)
    ]
    means = torch.stack([r.image.mean(-1) for r in runs])  # (24, H, W)
    predicted = torch.stack([r.variance[..., 0] for r in runs]).mean(0)
    empirical = means.var(0, unbiased=True)
    assert all(torch.equal(r.variance[..., 0], r.variance[..., 1]) for r in runs)
    lit = empirical > 0
    ratio = float((predicted[lit] / empirical[lit]).median())
    assert 0.8 < ratio < 1.2, ratio
    one = render(scene, RenderSettings(width=12, height=12, spp=1, seed=0, core=core))
    second_moment = one.image.mean(-1) ** 2
    assert torch.allclose(one.variance[..., 0], second_moment, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("core", ["numba", "torch"])
def test_reflected_variance_is_that_of_the_image_less_the_emission_seen_directly(core):
    """The reflected-variance AOV is the variance of the estimate of image - emission (what
    the denoiser filters): over 24 independent renders it matches the empirical variance of
    that difference (median ratio within 20 % of 1); where no path saw a light it equals the
    variance AOV, and on the pixels a light's edge crosses (the variance of the light's
    antialiasing) it is far below it."""
    scene = builtin_scene("cornell-box")
    settings = dict(width=16, height=16, spp=16, sampler="independent", core=core)
    runs = [render(scene, RenderSettings(**settings, seed=s)) for s in range(24)]
    reflected = torch.stack([(r.image - r.emission).mean(-1) for r in runs])  # (24, H, W)
    predicted = torch.stack([r.reflected_variance[..., 0] for r in runs]).mean(0)
    empirical = reflected.var(0, unbiased=True)
    lit = empirical > 0
    ratio = float((predicted[lit] / empirical[lit]).median())
    assert 0.8 < ratio < 1.2, ratio
    r = runs[0]
    dark = r.emission.amax(-1) == 0  # no path of this render saw a light directly
    assert dark.sum() > 100
    assert torch.allclose(r.reflected_variance[dark], r.variance[dark], rtol=1e-9, atol=1e-15)
    seen = r.emission.mean(-1)
    edge = (seen > 0) & (seen < 0.9 * seen.max())  # a light covers part of the pixel
    assert edge.any()
    assert (r.reflected_variance[..., 0][edge] < 0.1 * r.variance[..., 0][edge]).all()


def test_iterations_are_combined_by_inverse_variance_from_the_other_pixels():
    from rendering.driver import _combine

    g = torch.Generator().manual_seed(0)
    pixels = 50
    noisy = 1 + 2.0 * torch.randn(4, pixels, generator=g, dtype=torch.float64)  # variance 4 per pass
    clean = 1 + 1.0 * torch.randn(16, pixels, generator=g, dtype=torch.float64)  # variance 1
    its = [_iteration(noisy), _iteration(clean)]
    image, weights, _ = _combine(its)
    for p in (0, 17):
        others = [q for q in range(pixels) if q != p]
        v = [float(s[:, others].var(0, unbiased=True).mean()) for s in (noisy, clean)]
        v[0] = max(v[0], v[1])  # the earlier iteration is no better per pass than the later
        w = torch.tensor([4 / v[0], 16 / v[1]], dtype=torch.float64)
        w = w / w.sum()
        expected = w[0] * noisy[:, p].mean() + w[1] * clean[:, p].mean()
        assert abs(float(image[p, 0]) - float(expected)) < 1e-12
    assert abs(sum(weights) - 1) < 1e-12 and 0.05 < weights[0] < 0.12  # about 1 / 17
    # an empty iteration (a spent budget) gets no weight; one pass has no variance: no weight
    one = _iteration(noisy[:1])
    image2, weights2, _ = _combine([one, *its, {**_iteration(clean[:0]), "passes": 0}])
    assert weights2[0] == 0 and weights2[-1] == 0 and torch.allclose(image2, image)
    # one pixel: no other pixels to take a variance from, the plain mean of all passes
    image1, _, _ = _combine([_iteration(noisy[:, :1]), _iteration(clean[:, :1])])
    assert abs(float(image1[0, 0]) - float(torch.cat([noisy[:, 0], clean[:, 0]]).mean())) < 1e-12


def test_coincident_shapes_are_refused_naming_both():
    import copy

    doubled = copy.deepcopy(CORNELL_BOX)
    doubled["shapes"] = doubled["shapes"] * 2  # every shape twice: the light would count twice
    with pytest.raises(SceneError, match="quads 5 and 23 .* counts its light twice"):
        scene_from_dict(doubled)
    light = copy.deepcopy(CORNELL_BOX)
    light["shapes"].append(next(s for s in CORNELL_BOX["shapes"] if s.get("material") == "light"))
    with pytest.raises(SceneError, match="'light', 'light'\\) overlap on the same plane"):
        scene_from_dict(light)


def test_render_keeps_an_existing_out_and_locks_it(tmp_path, capsys):
    """A render never replaces an existing --out silently (--overwrite does), and a second
    run on an --out that is being written stops at once (exit 2), nothing lost."""
    import fcntl

    from rendering.cli import main

    out = tmp_path / "a.exr"
    base = ["render", "--width", "8", "--height", "8", "--spp", "2", "--no-progress", "--out", str(out)]
    assert main(base) == 0
    before = out.read_bytes()
    assert main([*base, "--seed", "3"]) == 2
    assert "already exist (from an earlier run); pass --overwrite" in capsys.readouterr().err
    assert out.read_bytes() == before
    with open(tmp_path / ".a.exr.lock", "w") as lock:  # another run holds the name
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main([*base, "--overwrite"]) == 2
        assert "being written by another run" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main([*base, "--overwrite", "--seed", "3"]) == 0 and out.read_bytes() != before


def test_unknown_option_is_reported_against_its_subcommand_with_the_closest_one(capsys):
    from rendering.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["render", "--sppp", "3"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "mcnn-render render: error: unrecognized arguments: --sppp (did you mean --spp?)" in err
