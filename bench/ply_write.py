"""Benchmark: write and read 3DGS PLY files (structsplat.formats.ply), with plyfile as a reference.

Run: ``python bench/ply_write.py [--n 100000] [--repeat 7]``. Prints, for SH degree 0 and 3,
the best and median wall time of ``write_ply`` (conversion + atomic write + fsync) and
``read_ply`` (parse + conversion to activated Gaussians); then the raw records alone
(``write_ply_array`` / ``read_ply_array``) next to plyfile writing and reading the same records
(plyfile does not fsync; its memory-mapped records are copied so that the data are really read). Files go to a temporary folder on the same disk as the system temp.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement
from timing import timed

from structsplat.formats.ply import (
    gaussians_to_ply_array,
    read_ply,
    read_ply_array,
    write_ply,
    write_ply_array,
)
from structsplat.types import Gaussians


def make_gaussians(n: int, sh_degree: int, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2 - 1
    quats = torch.randn(n, 4, generator=g)
    return Gaussians(
        means=torch.randn(n, 3, generator=g),
        quats=quats / quats.norm(dim=1, keepdim=True),
        scales=torch.rand(n, 3, generator=g) * 0.05 + 1e-4,
        opacities=torch.rand(n, generator=g),
        colors=torch.rand(n, 3, generator=g),
        sh_rest=torch.randn(n, k, 3, generator=g) * 0.1 if k else None,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="number of Gaussians")
    parser.add_argument("--repeat", type=int, default=7, help="timed repetitions")
    args = parser.parse_args()
    print(f"PLY I/O, {args.n} Gaussians, {args.repeat} runs; {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'case':<40}{'best s':>9}{'median s':>10}{'MB':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for degree in (0, 3):
            g = make_gaussians(args.n, degree)
            ours = Path(tmp) / f"ours_sh{degree}.ply"
            ref = Path(tmp) / f"plyfile_sh{degree}.ply"
            records = gaussians_to_ply_array(g)

            def plyfile_write(records=records, ref=ref) -> None:
                PlyData([PlyElement.describe(records, "vertex")]).write(str(ref))

            rows = [
                (f"write_ply, SH {degree}", lambda g=g, ours=ours: write_ply(ours, g), ours),
                (f"read_ply, SH {degree}", lambda ours=ours: read_ply(ours), ours),
                (f"write_ply_array (records), SH {degree}",
                 lambda records=records, ours=ours: write_ply_array(ours, records), ours),
                (f"read_ply_array (records), SH {degree}", lambda ours=ours: read_ply_array(ours), ours),
                (f"plyfile write (records), SH {degree}", plyfile_write, ref),
                (f"plyfile read (records), SH {degree}",
                 lambda ref=ref: np.array(PlyData.read(str(ref))["vertex"].data), ref),
            ]
            for name, fn, path in rows:
                best, median = timed(fn, args.repeat, warmup=True)
                print(f"{name:<40}{best:>9.4f}{median:>10.4f}{path.stat().st_size / 1e6:>8.1f}")


if __name__ == "__main__":
    main()
