"""Benchmark the keypoint matching of the camera solve: OpenCV's brute-force matcher against ours.

On two photos of ``examples/fox`` at the sizes ``reconstruct`` detects on for ``structsplat-lite``
(SIFT on 336×588 copies, ASIFT on 224×392), it times ``cv2.BFMatcher(NORM_L2).knnMatch`` with the
ratio test in Python (what :func:`structsplat.geometry.features.match` did before session 14) and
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

from structsplat.geometry.features import Features, detect, match

FOX = Path(__file__).resolve().parents[1] / "examples" / "fox" / "images"


def opencv_match(a: Features, b: Features, ratio: float, distinct_px: float) -> np.ndarray:
    """The matches with OpenCV's matcher (the same rules as ``match``)."""
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.descriptors, b.descriptors, k=2 if distinct_px <= 0 else 8)
    pairs = []
    for m in knn:
        far = [n for n in m[1:] if distinct_px <= 0 or np.abs(b.points[n.trainIdx] - b.points[m[0].trainIdx]).max()
               > distinct_px][:1]
        if (not far and distinct_px > 0) or (far and m[0].distance < ratio * far[0].distance):
            pairs.append((m[0].queryIdx, m[0].trainIdx))
    out = np.array(pairs, np.int64).reshape(-1, 2)
    out = out[np.sort(np.unique(out[:, 1], return_index=True)[1])]
    if distinct_px > 0:
        key = np.round(np.concatenate([a.points[out[:, 0]], b.points[out[:, 1]]], axis=1) / distinct_px)
        out = out[np.sort(np.unique(key, axis=0, return_index=True)[1])]
    return out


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
        t_cv, ref = _best(lambda a=a, b=b, d=distinct_px: opencv_match(a, b, 0.8, d))
        t_ours, ours = _best(lambda a=a, b=b, d=distinct_px: match(a, b, distinct_px=d))
        same = len(ref) == len(ours) and bool((ref == ours).all())
        print(f"| {kind} | {w}×{h} | {len(a)}, {len(b)} | {len(ours)} | {t_cv:.3f} | {t_ours:.3f} | {same} |")


if __name__ == "__main__":
    main()
