"""Depth against the frames' geometry: the held-out agreement of each view's depth with SfM, per scene.

For each scene (a folder of images or a video), SfM runs over its frames as ``reconstruct`` does, the
model runs on the views chosen by overlap, and each registered view's SfM points are split: 80 % are
given to the depth fit (:func:`structsplat.cameras.depth_fit.fit_depth`), the other 20 % judge it.
Printed per view: the held-out Spearman rank correlation and median relative error of

- ``network``: the network's depth with one scale for the view (the median ratio), and
- ``fitted``: the fitted depth,

and per scene the mean relative depth disagreement of overlapping views
(:func:`structsplat.cameras.agreement.depth_disagreement`) with the network's depths (one scale per
view) and with the fitted ones, both under the SfM cameras, and the SfM time.

Usage::

    python bench/depth_fit.py examples/fox/images DTU_FOLDER/images clip.mp4 --views 4
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def scene(path: str, views: int, model: str, seed: int) -> None:
    import torch

    from structsplat.cameras.agreement import depth_disagreement
    from structsplat.cameras.depth_fit import fit_depth, sample_map
    from structsplat.cameras.place import model_space_cameras, observations_in_model
    from structsplat.cameras.prepare import prepare_views
    from structsplat.inputs.preprocess import preprocess_images
    from structsplat.models.inference import run_model
    from structsplat.models.presets import create_model

    t0 = time.perf_counter()
    prep = prepare_views(path, views=views, cameras="sfm")
    t_sfm = time.perf_counter() - t0
    net = create_model(model).model
    pre = preprocess_images(prep.images, net.image_size)
    pred = run_model(net, pre.images, torch.device("cpu"), torch.float32, views)
    sfm = prep.sfm
    h, w = pre.size
    k, e = model_space_cameras(sfm, prep.positions, (h, w), pre.transposed)
    swap = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 1.0]]) if pre.transposed else np.eye(3)
    pts = sfm.points @ swap.T
    rng = np.random.default_rng(seed)
    net_depth = pred.depth[0].float().numpy().astype(np.float64)
    one_scale, fitted = np.zeros_like(net_depth), np.zeros_like(net_depth)
    print(f"\n{path}: SfM {sfm.num_registered}/{len(sfm.names)} frames, {len(sfm.points)} points, {t_sfm:.1f} s "
          f"(decode + SfM); views {[f.name for f in prep.frames]}")
    print("| view | points | network rank corr | network median rel | fitted rank corr | fitted median rel |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for v, f in enumerate(prep.positions):
        idx, uv = observations_in_model(sfm, f, (h, w), pre.transposed)
        z = (pts[idx] @ e[v][:3, :3].T + e[v][:3, 3])[:, 2]
        order = rng.permutation(len(z))
        cut = int(0.8 * len(z))
        fit_i, test_i = order[:cut], order[cut:]
        fit = fit_depth(net_depth[v], uv[fit_i], z[fit_i])
        fitted[v] = fit.depth
        d_net = sample_map(net_depth[v], uv[test_i])
        s = np.median(z[fit_i] / sample_map(net_depth[v], uv[fit_i]))
        one_scale[v] = net_depth[v] * s
        d_fit = sample_map(fit.depth.astype(np.float64), uv[test_i])
        zt = z[test_i]
        print(f"| {prep.frames[v].name} | {len(z)} | {_spearman(d_net, zt):.3f} | {np.median(np.abs(d_net * s - zt) / zt):.3f} "
              f"| {_spearman(d_fit, zt):.3f} | {np.median(np.abs(d_fit - zt) / zt):.3f} |")
    before = depth_disagreement(one_scale, k, e)
    after = depth_disagreement(fitted, k, e)
    fmt = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
    print(f"depth disagreement of overlapping views: network (one scale a view) {fmt(before)}, fitted {fmt(after)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scenes", nargs="+")
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--model", default="structsplat-lite")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for path in args.scenes:
        scene(path, args.views, args.model, args.seed)


if __name__ == "__main__":
    main()
