#!/usr/bin/env python3
"""Writes the SSIM reference fixtures: image pairs (PNG) and scikit-image's SSIM and MSE of each.

    pip install scikit-image && python3 scripts/ssim_fixtures.py

The Rust SSIM (src/eval/metrics.rs) must match these values; run this again only to add cases.
"""
import json
import pathlib

import numpy as np
import skimage
from skimage.metrics import structural_similarity
from skimage.filters import gaussian

out = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "ssim"
out.mkdir(parents=True, exist_ok=True)
rng = np.random.default_rng(0)
size = 120


def disc(cx, cy, r, colour):
    y, x = np.mgrid[0:size, 0:size]
    image = np.zeros((size, size, 3))
    image[(x - cx) ** 2 + (y - cy) ** 2 <= r * r] = colour
    return image


def to_u8(image):
    return np.clip(np.round(image * 255), 0, 255).astype(np.uint8)


noise = rng.random((size, size, 3))
pairs = {
    "noise_vs_blurred": (noise, gaussian(noise, sigma=1.0, channel_axis=-1)),
    "disc_vs_shifted_disc": (disc(60, 60, 30, [0.9, 0.4, 0.1]), disc(66, 57, 28, [0.8, 0.5, 0.1])),
    "disc_vs_black": (disc(50, 70, 35, [0.2, 0.7, 0.9]), np.zeros((size, size, 3))),
    "noise_vs_noisier": (noise, np.clip(noise + rng.normal(0, 0.2, noise.shape), 0, 1)),
    "gradient_vs_itself": (np.tile(np.linspace(0, 1, size)[None, :, None], (size, 1, 3)),) * 2,
}
cases = []
for name, (a, b) in pairs.items():
    a8, b8 = to_u8(a), to_u8(b)
    skimage.io.imsave(out / f"{name}_a.png", a8, check_contrast=False)
    skimage.io.imsave(out / f"{name}_b.png", b8, check_contrast=False)
    af, bf = a8 / 255.0, b8 / 255.0
    ssim = structural_similarity(af, bf, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                 data_range=1.0, channel_axis=-1)
    cases.append({"a": f"{name}_a.png", "b": f"{name}_b.png", "ssim": float(ssim),
                  "mse": float(np.mean((af - bf) ** 2))})
(out / "values.json").write_text(json.dumps(cases, indent=1) + "\n")
print(json.dumps(cases, indent=1), f"\nscikit-image {skimage.__version__}")
