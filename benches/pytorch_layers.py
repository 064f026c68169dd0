"""The PyTorch twin of `shapepose bench train --profile`'s per-layer table: each convolution of the
encoder (with its LeakyReLU) and each block of the decoder (bilinear upsampling, convolution,
LeakyReLU but for the last) alone, at 128 images (a VAEsp step at batch 32), forward and backward
ms, median of 7 after 2 warm-ups.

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
ENCODER = [  # in, out, input side (stride 2)
    (3, 4, 120), (4, 8, 60), (8, 16, 30), (16, 32, 15), (32, 64, 8), (64, 128, 4),
]
DECODER = [  # in, out, input side, upsampled side (stride 1)
    (128, 64, 2, 4), (64, 32, 4, 8), (32, 16, 8, 15), (16, 8, 15, 30), (8, 4, 30, 60), (4, 3, 60, 120),
]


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

    for k, (ci, co, side) in enumerate(ENCODER):
        conv = nn.Conv2d(ci, co, 3, stride=2, padding=1).to(memory_format=layout)
        # The encoder's first layer reads images, which need no gradient.
        x = torch.rand(n, ci, side, side).contiguous(memory_format=layout).requires_grad_(k > 0)
        report(f"encoder conv {k + 1}: {ci}→{co} @ {side}→{(side + 1) // 2}", lambda: F.leaky_relu(conv(x), SLOPE))
    for k, (ci, co, source, target) in enumerate(DECODER):
        conv = nn.Conv2d(ci, co, 3, padding=1).to(memory_format=layout)
        x = torch.rand(n, ci, source, source).contiguous(memory_format=layout).requires_grad_()
        activated = k < len(DECODER) - 1

        def block():
            y = conv(F.interpolate(x, size=(target, target), mode="bilinear", align_corners=False))
            return F.leaky_relu(y, SLOPE) if activated else y

        report(f"decoder block {k + 1}: {ci}→{co} @ {source}→{target}", block)
    print(f"  {'total':<44} {total[0]:6.1f} / {total[1]:7.1f}")


if __name__ == "__main__":
    main()
