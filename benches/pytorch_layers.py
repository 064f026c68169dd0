"""The PyTorch twin of `shapepose bench train --profile`'s per-layer table: each convolution (with
its LeakyReLU, as the models fuse it) and each bilinear upsampling of the encoder and decoder alone,
at 128 images (a VAEsp step at batch 32), forward and backward ms, median of 7 after 2 warm-ups.

    python3 benches/pytorch_layers.py                  # channels-last (oneDNN), PyTorch's fastest fp32
    python3 benches/pytorch_layers.py --nchw           # PyTorch's default layout
"""
import argparse
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

SLOPE = 0.01
CONVS = [  # name, in, out, input side, stride
    ("encoder conv 1", 3, 4, 120, 2), ("encoder conv 2", 4, 8, 60, 2), ("encoder conv 3", 8, 16, 30, 2),
    ("encoder conv 4", 16, 32, 15, 2), ("encoder conv 5", 32, 64, 8, 2), ("encoder conv 6", 64, 128, 4, 2),
    ("decoder conv 1", 128, 64, 4, 1), ("decoder conv 2", 64, 32, 8, 1), ("decoder conv 3", 32, 16, 15, 1),
    ("decoder conv 4", 16, 8, 30, 1), ("decoder conv 5", 8, 4, 60, 1), ("decoder conv 6", 4, 3, 120, 1),
]
UPSAMPLES = [("decoder upsample 1", 128, 2, 4), ("decoder upsample 2", 64, 4, 8), ("decoder upsample 3", 32, 8, 15),
             ("decoder upsample 4", 16, 15, 30), ("decoder upsample 5", 8, 30, 60), ("decoder upsample 6", 4, 60, 120)]


def median_ms(f, repeats=7, warmup=2):
    times = []
    for _ in range(warmup + repeats):
        start = time.perf_counter()
        f()
        times.append(time.perf_counter() - start)
    return statistics.median(times[warmup:]) * 1e3


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--images", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--nchw", action="store_true", help="PyTorch's default layout instead of channels-last")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    layout = torch.contiguous_format if args.nchw else torch.channels_last
    n = args.images
    print(f"pytorch {torch.__version__}, {'NCHW' if args.nchw else 'channels-last'} fp32, {n} images, "
          f"{torch.get_num_threads()} threads (forward / backward ms):")
    total = [0.0, 0.0]

    def report(name, forward):
        y = forward()
        grad = torch.rand_like(y)
        f = median_ms(forward)
        fb = median_ms(lambda: forward().backward(grad))
        total[0] += f
        total[1] += fb - f
        print(f"  {name:<44} {f:6.1f} / {fb - f:7.1f}")

    for name, ci, co, side, stride in CONVS:
        conv = nn.Conv2d(ci, co, 3, stride=stride, padding=1).to(memory_format=layout)
        # The encoder's first layer reads images, which need no gradient.
        x = torch.rand(n, ci, side, side).contiguous(memory_format=layout).requires_grad_(name != "encoder conv 1")
        activated = name != "decoder conv 6"
        report(f"{name}: {ci}→{co} @ {side}", lambda: F.leaky_relu(conv(x), SLOPE) if activated else conv(x))
    for name, c, source, target in UPSAMPLES:
        x = torch.rand(n, c, source, source).contiguous(memory_format=layout).requires_grad_()
        report(f"{name}: {c} ch {source}→{target}",
               lambda: F.interpolate(x, size=(target, target), mode="bilinear", align_corners=False))
    print(f"  {'total':<44} {total[0]:6.1f} / {total[1]:7.1f}")


if __name__ == "__main__":
    main()
