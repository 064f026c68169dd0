"""The PyTorch twin of `shapepose bench train`: the same three models (shapes, layers, loss) and
the same timing (forward incl. loss read-back, backward, Adam), on random images in [0, 1].

    pip install torch
    python3 benches/pytorch_step.py --model vaesp --batch 32 --threads 2
    python3 benches/pytorch_step.py --channels-last           # PyTorch at its best in fp32
    python3 benches/pytorch_step.py --channels-last --bf16    # and with bf16 autocast

Prints the parameter count (must equal `shapepose bench train`'s) and ms per phase.
`--channels-last` keeps the images and the convolution weights in NHWC (torch.channels_last), which
routes the CPU convolutions through oneDNN; `--bf16` runs the forward pass under CPU autocast to
bfloat16 (float32 weights and optimiser, as mixed precision does).
"""
import argparse
import contextlib
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

CHANNELS = [4, 8, 16, 32, 64, 128]
SIZES = [60, 30, 15, 8, 4, 2]
SLOPE = 0.01


class Encoder(nn.Module):
    def __init__(self):
        super().__init__()
        ins = [3] + CHANNELS[:-1]
        self.convs = nn.ModuleList(nn.Conv2d(i, o, 3, stride=2, padding=1) for i, o in zip(ins, CHANNELS))

    def forward(self, x):
        for conv in self.convs:
            x = F.leaky_relu(conv(x), SLOPE)
        return x.flatten(1)


class Head(nn.Module):
    def __init__(self, inputs, dim):
        super().__init__()
        self.mean = nn.Linear(inputs, dim)
        self.log_var = nn.Linear(inputs, dim)

    def forward(self, x):
        return self.mean(x), self.log_var(x).clamp(-10, 10)


class Decoder(nn.Module):
    def __init__(self, inputs):
        super().__init__()
        self.input = nn.Linear(inputs, CHANNELS[-1] * 2 * 2)
        chans = CHANNELS[::-1] + [3]
        self.convs = nn.ModuleList(nn.Conv2d(i, o, 3, padding=1) for i, o in zip(chans[:-1], chans[1:]))
        self.sizes = SIZES[::-1][1:] + [120]

    def forward(self, z):
        x = F.leaky_relu(self.input(z), SLOPE).view(-1, CHANNELS[-1], 2, 2)
        for i, (conv, size) in enumerate(zip(self.convs, self.sizes)):
            x = conv(F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False))
            if i < len(self.convs) - 1:
                x = F.leaky_relu(x, SLOPE)
        return x


class Transition(nn.Module):
    def __init__(self, latent):
        super().__init__()
        widths = [latent + 7, 64, 128, 128]
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(widths[:-1], widths[1:]))
        self.head = Head(128, latent)

    def forward(self, state, action):
        x = torch.cat([state, action], 1)
        for layer in self.layers:
            x = F.leaky_relu(layer(x), SLOPE)
        return self.head(x)


def sample(mean, log_var):
    return mean + (0.5 * log_var).exp() * torch.randn_like(mean)


def kl_standard(mean, log_var):
    return 0.5 * (log_var.exp() + mean.square() - log_var - 1).sum(1)


def kl(m1, lv1, m2, lv2):
    return 0.5 * (lv2 - lv1 + (lv1.exp() + (m1 - m2).square()) / lv2.exp() - 1).sum(1)


def sse(output, target):
    return (output - target).square().flatten(1).sum(1)


class Vae(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder, self.latent = Encoder(), Head(512, 24)
        self.decoder, self.transition = Decoder(24), Transition(24)

    def objective(self, first, nxt, first_pose, next_pose, action, partner):
        b = first.shape[0]
        m, lv = self.latent(self.encoder(torch.cat([first, nxt])))
        state = sample(m[:b], lv[:b])
        pm, plv = self.transition(state, action)
        decoded = self.decoder(torch.cat([state, sample(pm, plv)]))
        return (sse(decoded[:b], first), sse(decoded[b:], nxt),
                kl_standard(m[:b], lv[:b]).mean(), kl(m[b:], lv[b:], pm, plv).mean())


class Gqn(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder, self.latent = Encoder(), Head(512, 24)
        self.viewpoint, self.decoder = nn.Linear(31, 128), Decoder(128)

    def objective(self, first, nxt, first_pose, next_pose, action, partner):
        b = first.shape[0]
        m, lv = self.latent(self.encoder(first))
        z = sample(m, lv)
        code = F.leaky_relu(self.viewpoint(torch.cat([torch.cat([z, z]), torch.cat([first_pose, next_pose])], 1)), SLOPE)
        decoded = self.decoder(code)
        return (sse(decoded[:b], first), sse(decoded[b:], nxt), kl_standard(m, lv).mean(), torch.zeros(()))


class Vaesp(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder, self.shape, self.pose = Encoder(), Head(512, 16), Head(512, 8)
        self.decoder, self.transition = Decoder(24), Transition(8)

    def objective(self, first, nxt, first_pose, next_pose, action, partner):
        b = first.shape[0]
        pf, pn = partner
        features = self.encoder(torch.cat([first, pf, nxt, pn]))
        sm, slv = self.shape(features)
        pm, plv = self.pose(features)
        shapes = sample(sm[:2 * b], slv[:2 * b])
        poses = sample(pm[:2 * b], plv[:2 * b])
        tm, tlv = self.transition(poses, torch.cat([action, action]))
        next_poses = sample(tm, tlv)
        # B's shape in A's pose draws B's view (same viewpoint), A's shape in B's pose A's view.
        swapped = torch.cat([shapes[b:], shapes[:b]])
        decoded = self.decoder(torch.cat([torch.cat([swapped, shapes]), torch.cat([poses, next_poses])], 1))
        return (sse(decoded[:2 * b], torch.cat([pf, first])), sse(decoded[2 * b:], torch.cat([nxt, pn])),
                (kl_standard(sm[:2 * b], slv[:2 * b]) + kl_standard(pm[:2 * b], plv[:2 * b])).mean(),
                kl(pm[2 * b:], plv[2 * b:], tm, tlv).mean())


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", default="vaesp", choices=["vae", "gqn", "vaesp"])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--channels-last", action="store_true",
                        help="NHWC images and convolution weights (oneDNN convolutions)")
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast of the forward pass")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = {"vae": Vae, "gqn": Gqn, "vaesp": Vaesp}[args.model]()
    layout = torch.channels_last if args.channels_last else torch.contiguous_format
    model = model.to(memory_format=layout)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-8)
    b = args.batch
    image = lambda: torch.rand(b, 3, 120, 120).contiguous(memory_format=layout)
    autocast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if args.bf16 else contextlib.nullcontext
    inputs = (image(), image(), torch.randn(b, 7), torch.randn(b, 7), torch.randn(b, 7),
              (image(), image()) if args.model == "vaesp" else None)
    tolerance, lam = 280.0, 1.0
    times = {"forward": [], "backward": [], "adam": [], "step": []}
    for i in range(args.warmup + args.steps):
        start = time.perf_counter()
        with autocast():
            recon, pred, kl_prior, kl_transition = model.objective(*inputs)
            loss = kl_prior + kl_transition + lam * (0.5 * (recon.float().mean() + pred.float().mean()) - tolerance)
        loss.item()
        forward = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        backward = time.perf_counter()
        optimizer.step()
        end = time.perf_counter()
        if i >= args.warmup:
            times["forward"].append(forward - start)
            times["backward"].append(backward - forward)
            times["adam"].append(end - backward)
            times["step"].append(end - start)
    params = sum(p.numel() for p in model.parameters())
    images = b * (4 if args.model == "vaesp" else 2)
    mode = ("channels-last" if args.channels_last else "default NCHW") + (" + bf16 autocast" if args.bf16 else " fp32")
    print(f"pytorch {torch.__version__} {args.model} batch {b}, {mode} ({torch.get_num_threads()} threads, {params} parameters, {images} images/step):")
    for name, values in times.items():
        ms = [v * 1e3 for v in values]
        print(f"  {name:<8} {statistics.median(ms):>8.1f} ms median  {statistics.mean(ms):>8.1f} ms mean")
    step = statistics.median(times["step"])
    print(f"  {1 / step:.1f} steps/s, {images / step:.0f} images/s (median step, {args.steps} timed steps)")


if __name__ == "__main__":
    main()
