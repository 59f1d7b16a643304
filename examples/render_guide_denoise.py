"""Render the Cornell box, guide it, denoise it, and write EXR and PNG files.

1. renders the Cornell box at 16 spp with BSDF + NEE (MIS) and its albedo, normal
   and emission AOVs;
2. trains a Q-learning guide (Dahm & Keller 2017) on separate passes, freezes it and
   renders the same image guided;
3. denoises the unguided render with the shipped Noise2Noise model in ONNX Runtime,
   the light seen directly kept out of the filter (the emission AOV: without it the
   light blooms into its neighbours and the linear RMSE gets 2.3x worse);
4. writes everything as EXR (linear HDR) with PNG previews, and prints the RMSE (linear)
   and PSNR (sRGB) of each against a 256-spp render. Measured: RMSE 0.0248 -> 0.0126 and
   PSNR 29.4 -> 38.9 dB at 512x512; 0.0283 -> 0.0190, 29.3 -> 36.0 dB at 256x256.

Takes about 46 seconds on 2 cores at 512x512 (measured); ``--small`` (256x256) about 13 seconds.

    python examples/render_guide_denoise.py [--small] [--out DIR]
"""

import argparse
from pathlib import Path

import numpy as np

from rendering.denoise import OnnxDenoiser
from rendering.driver import RenderSettings, render, train_guide
from rendering.guiding.options import GUIDE_NONE, GUIDE_Q_LEARNING
from rendering.guiding.qlearning import QGuide
from rendering.image import psnr, rmse, write_exr, write_png
from rendering.scene.builtin import builtin_scene
from rendering.tracer.pathtracer_numba import compile_notice

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--small", action="store_true", help="256x256 instead of 512x512")
parser.add_argument("--out", default="out/example", help="folder for the EXR and PNG files")
parser.add_argument("--overwrite", action="store_true", help="replace the images of an earlier run in --out")
args = parser.parse_args()
if (Path(args.out) / "reference.exr").exists() and not args.overwrite:  # before minutes of work
    parser.error(f"--out {args.out} holds an earlier run's images; pass --overwrite or choose another --out")

size = 256 if args.small else 512
scene = builtin_scene("cornell-box")
for kind, what in ((GUIDE_NONE, "the path loop"), (GUIDE_Q_LEARNING, "the Q-guided path loop")):
    if notice := compile_notice(kind, what):  # a fresh installation compiles before its first render
        print(notice, flush=True)
settings = RenderSettings(width=size, height=size, spp=16, seed=0)
noisy = render(scene, settings)
reference = render(scene, RenderSettings(width=size, height=size, spp=256, seed=1)).image

guide = QGuide.for_scene(scene)
training = train_guide(scene, settings, guide, spp=32)  # separate passes, then frozen
guided = render(scene, settings, guide=guide)

# the AOVs as the model wants them: albedo, normal, the emission kept out, its variance AOV
denoised = OnnxDenoiser().denoise_render(noisy)

out = Path(args.out)
write_exr(out / "reference.exr", reference)
write_png(out / "reference.png", reference)
print(f"reference: 256 spp -> {out / 'reference'}.exr, .png")
for name, image in [("noisy", noisy.image), ("guided", guided.image), ("denoised", denoised)]:
    write_exr(out / f"{name}.exr", image)
    write_png(out / f"{name}.png", image)
    shown = psnr(np.asarray(image), reference.numpy())
    print(
        f"{name:>9}: RMSE {rmse(image, reference):.4f}, PSNR (sRGB) {shown:.2f} dB -> {out / name}.exr, .png"
    )
write_exr(out / "albedo.exr", noisy.albedo)
write_exr(out / "normal.exr", noisy.normal)
write_exr(out / "emission.exr", noisy.emission)
print(
    f"guide: trained on {training['spp']} spp in {training['seconds']:.1f} s, {guide.stats()['cells']} cells"
)
