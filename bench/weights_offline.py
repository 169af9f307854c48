"""Benchmark: how long the weight commands take to give up when the hub cannot be reached.

The tests assert the behaviour (``HF_HUB_OFFLINE=1`` is honoured before any lookup or connection; an
unreachable endpoint costs one probe with a timeout and no huggingface_hub call); this prints the time
the user waits, best and median of ``--repeat`` runs, each against an empty cache:

- ``structsplat weights download`` with ``HF_HUB_OFFLINE=1``, as a fresh process (start-up included)
  and in-process;
- ``resolve`` of a missing ``hf://`` file with ``HF_HUB_OFFLINE=1``;
- ``hub_reachable`` (one metadata request through huggingface_hub, no retries) against a refused port
  (127.0.0.1:9) and, with ``--blackhole``, against an address that is not routed (10.255.255.1: where
  packets are dropped silently, the probe waits for its timeout; where the route is refused at once, it
  returns at once).

Run: ``python bench/weights_offline.py [--repeat 5] [--blackhole]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from timing import timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--blackhole", action="store_true", help="also probe an address that never answers")
    args = parser.parse_args()

    from typer.testing import CliRunner

    from structsplat.errors import CheckpointError
    from structsplat.weights.sources import hub_reachable, resolve
    from structsplat_cli.app import app

    cache = Path(tempfile.mkdtemp(prefix="structsplat_bench_cache_"))
    offline = {**os.environ, "HF_HUB_OFFLINE": "1"}
    cli = [sys.executable, "-m", "structsplat_cli.main", "weights", "download", "--cache", str(cache), "--quiet"]

    def subprocess_download() -> None:
        code = subprocess.run(cli, env=offline, capture_output=True).returncode
        assert code == 1, code

    runner = CliRunner()

    def inprocess_download() -> None:
        assert runner.invoke(app, ["weights", "download", "--cache", str(cache), "--quiet"],
                             env={"HF_HUB_OFFLINE": "1"}).exit_code == 1

    def resolve_missing() -> None:
        try:
            resolve("hf://DazzlingSun/structsplat/pytorch_model.bin", cache=cache)
        except CheckpointError:
            return
        raise AssertionError("resolve found a file in an empty cache")

    rows = [("weights download, HF_HUB_OFFLINE=1, fresh process", subprocess_download),
            ("weights download, HF_HUB_OFFLINE=1, in-process", inprocess_download)]
    os.environ["HF_HUB_OFFLINE"] = "1"
    rows.append(("resolve missing hf:// file, HF_HUB_OFFLINE=1", resolve_missing))
    results = [(name, *timed(fn, args.repeat)) for name, fn in rows]
    del os.environ["HF_HUB_OFFLINE"]
    import huggingface_hub.constants

    huggingface_hub.constants.HF_HUB_OFFLINE = False  # read when the in-process download above imported it
    os.environ["HF_ENDPOINT"] = "http://127.0.0.1:9"
    results.append(("hub_reachable, refused port 127.0.0.1:9", *timed(lambda: hub_reachable(), args.repeat)))
    if args.blackhole:
        os.environ["HF_ENDPOINT"] = "http://10.255.255.1"
        results.append(("hub_reachable(timeout=1.0), 10.255.255.1 (unroutable)",
                        *timed(lambda: hub_reachable(timeout=1.0), args.repeat)))
    width = max(len(r[0]) for r in results)
    print(f"{'case':<{width}}  {'best ms':>9}  {'median ms':>9}   ({args.repeat} runs)")
    for name, best, median in results:
        print(f"{name:<{width}}  {best * 1e3:9.2f}  {median * 1e3:9.2f}")


if __name__ == "__main__":
    main()
