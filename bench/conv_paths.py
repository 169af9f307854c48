"""Benchmark: ways to run the head's grouped 3x3 convolution on this CPU, against the default kernel.

Run: ``python bench/conv_paths.py [--size 74 130] [--threads 1]``; to see an AVX2 machine on an
AVX-512 one, prefix ``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2``.

The convolution is the official head's texture / fusion unit: 1280 -> 1280 channels in 5 groups of
256, 3x3, stride 1, zero padding, with bias, in float32. Each variant prints its best of three
times, its throughput in GFLOP/s (2 · MACs / s) and its largest difference from the default
grouped NCHW oneDNN kernel, which the model uses (the official code's kernel and rounding):

- grouped, channels-last input and weights (oneDNN's NHWC kernel);
- one dense 256 -> 256 convolution per group (NCHW, and channels-last);
- oneDNN off (``torch.backends.mkldnn.flags(enabled=False)``: PyTorch's own im2col + MKL sgemm).
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

CHANNELS, GROUPS = 1280, 5


def _best(fn, repeat: int = 3) -> float:
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, nargs=2, default=(74, 130), metavar=("H", "W"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    h, w = args.size
    per = CHANNELS // GROUPS
    x = torch.randn(1, CHANNELS, h, w)
    weight = torch.randn(CHANNELS, per, 3, 3) * 0.02
    bias = torch.randn(CHANNELS)
    xc, wc = x.contiguous(memory_format=torch.channels_last), weight.contiguous(memory_format=torch.channels_last)
    parts = [weight[i * per:(i + 1) * per].contiguous() for i in range(GROUPS)]
    parts_cl = [p.contiguous(memory_format=torch.channels_last) for p in parts]
    biases = bias.chunk(GROUPS)

    def per_group(inp, ws):
        return torch.cat([F.conv2d(inp[:, i * per:(i + 1) * per], ws[i], biases[i], 1, 1) for i in range(GROUPS)], 1)

    def no_onednn():
        with torch.backends.mkldnn.flags(enabled=False):
            return F.conv2d(x, weight, bias, 1, 1, 1, GROUPS)

    variants = {
        "grouped NCHW (default)": lambda: F.conv2d(x, weight, bias, 1, 1, 1, GROUPS),
        "grouped channels-last": lambda: F.conv2d(xc, wc, bias, 1, 1, 1, GROUPS),
        "per-group dense NCHW": lambda: per_group(x, parts),
        "per-group dense channels-last": lambda: per_group(xc, parts_cl),
        "oneDNN off (im2col + sgemm)": no_onednn,
    }
    flop = 2 * CHANNELS * per * 9 * h * w
    print(f"capability {torch.backends.cpu.get_cpu_capability()}, {torch.get_num_threads()} thread(s), "
          f"1x{CHANNELS}x{h}x{w}, {flop / 1e9:.1f} GFLOP a call")
    ref = variants["grouped NCHW (default)"]()
    for name, fn in variants.items():
        diff = float((fn() - ref).abs().max())
        t = _best(fn)
        print(f"{name:32s} {t:7.3f} s  {flop / t / 1e9:6.1f} GFLOP/s  max |diff| {diff:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
