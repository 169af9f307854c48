"""Benchmark the keypoint matching of the camera solve: OpenCV's brute-force matcher against ours.

On two photos of ``examples/fox`` at the sizes ``reconstruct`` detects on for ``structsplat-lite``
(SIFT on 336×588 copies, ASIFT on 224×392), it times ``match_opencv`` (OpenCV's brute-force matcher
and the ratio test in Python, the reference path) and
``match`` as it is now (a matrix product in torch, :func:`structsplat.geometry.features.nearest`),
checks that both give the same pairs, and prints the best of three runs of each.

    python bench/matching.py [--threads 1]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from structsplat.geometry.features import detect, match, match_opencv

FOX = Path(__file__).resolve().parents[1] / "examples" / "fox" / "images"


def _best(fn, runs: int = 3) -> tuple[float, np.ndarray]:
    times, out = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    print(f"threads {args.threads}; {cv2.getVersionString()} / torch {torch.__version__}")
    print("| keypoints | size | keypoints a view | matches | OpenCV matcher (s) | ours (s) | same pairs |")
    print("| --- | --- | ---: | ---: | ---: | ---: | --- |")
    for kind, (w, h), tilt, distinct_px in (("SIFT", (588, 336), 0, 0.0), ("ASIFT", (392, 224), 3, 1.0)):
        views = [cv2.cvtColor(cv2.resize(cv2.imread(str(FOX / n)), (w, h), interpolation=cv2.INTER_AREA),
                              cv2.COLOR_BGR2RGB).astype(np.float32) / 255 for n in ("0004.jpg", "0007.jpg")]
        a, b = (detect(v, max_tilt=tilt) for v in views)
        t_cv, ref = _best(lambda a=a, b=b, d=distinct_px: match_opencv(a, b, distinct_px=d))
        t_ours, ours = _best(lambda a=a, b=b, d=distinct_px: match(a, b, distinct_px=d))
        same = len(ref) == len(ours) and bool((ref == ours).all())
        print(f"| {kind} | {w}×{h} | {len(a)}, {len(b)} | {len(ours)} | {t_cv:.3f} | {t_ours:.3f} | {same} |")


if __name__ == "__main__":
    main()
