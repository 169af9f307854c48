"""Structure-from-motion time and outcome per scene: what ``reconstruct``'s SfM stage costs.

For each input (a folder of images or a video), the frames ``reconstruct`` would give SfM (up to 60,
evenly) are decoded once at 640 pixels on the longer side, then :func:`structsplat.cameras.sfm.run_sfm`
runs on them with the default settings and with the variants asked for. Printed per run: frames,
registered frames, points and the seconds of extraction, matching and mapping (wall time, with the
threads of ``--threads``), and the 1-minute load average after it (a loaded machine's times are not
comparable).

Usage::

    python bench/sfm.py examples/fox/images clip.mp4
    python bench/sfm.py clip.mp4 --features 4096 2048 --octave -1 0 --threads 2
"""

from __future__ import annotations

import argparse
import os
import time


def main() -> None:
    from structsplat.cameras.prepare import MAX_SFM_FRAMES, decode_small
    from structsplat.cameras.sfm import SfmOptions, run_sfm
    from structsplat.inputs.frames import gather_frames
    from structsplat.inputs.selection import sample_views

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("inputs", nargs="+")
    parser.add_argument("--features", type=int, nargs="+", default=[SfmOptions().max_features])
    parser.add_argument("--octave", type=lambda v: None if v == "auto" else int(v), nargs="+",
                        default=[SfmOptions().first_octave], help="-1, 0 or auto (the default's rule)")
    parser.add_argument("--threads", type=int, default=SfmOptions().threads)
    parser.add_argument("--max-frames", type=int, default=MAX_SFM_FRAMES)
    args = parser.parse_args()
    print("| input | features | first octave | frames | registered | points | extract s | match s | map s | total s | load |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for path in args.inputs:
        candidates = gather_frames(path)
        frames = sample_views(candidates, min(args.max_frames, len(candidates)), "uniform")
        small = decode_small(frames, SfmOptions().max_side)
        video = frames[0].video
        shared = video or len({im.shape[:2] for im in small}) == 1
        for features in args.features:
            for octave in args.octave:
                opts = SfmOptions(max_features=features, first_octave=octave, threads=args.threads)
                t0 = time.perf_counter()
                sfm = run_sfm(small, [f.name for f in frames], video=video, shared_camera=shared, options=opts)
                total = time.perf_counter() - t0
                s = sfm.seconds
                print(f"| {os.path.basename(path.rstrip('/'))} | {features} | {octave} | {len(frames)} | "
                      f"{sfm.num_registered} | {len(sfm.points)} | {s.get('extract', 0):.1f} | {s.get('match', 0):.1f} "
                      f"| {s.get('map', 0):.1f} | {total:.1f} | {os.getloadavg()[0]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
