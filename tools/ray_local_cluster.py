"""A throwaway Ray cluster on this machine's loopback, for the ``batch --ray`` tests and benchmark.

``LocalCluster(nodes=2, cpus_per_node=1)`` starts a head (``ray start --head``) and ``nodes - 1``
more nodes joined to it, each ``ray start --block`` in a session of its own, all with one temporary
``--temp-dir``, a fresh auth token (``RAY_AUTH_TOKEN``) and a small object store. Nodes listen on
127.0.0.2: Ray replaces 127.0.0.1 and "localhost" by the machine's outward address, and these
clusters must stay on the loopback. :meth:`LocalCluster.stop` ends every process of those sessions
(SIGTERM, then SIGKILL) and removes the temporary folder; :meth:`LocalCluster.survivors` names any
process still running from it (there should be none). ``ray stop`` is never used: it would end every
Ray process of this user on the machine, not only this cluster's.

Usage (also as a script: ``python tools/ray_local_cluster.py --nodes 2`` prints the address and
waits for Ctrl-C)::

    with LocalCluster(nodes=2, cpus_per_node=1) as cluster:
        subprocess.run(["structsplat", "batch", ..., "--ray", cluster.address], env=cluster.env())
"""

from __future__ import annotations

import argparse
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

IP = "127.0.0.2"
RAY = Path(sys.executable).with_name("ray")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((IP, 0))
        return s.getsockname()[1]


class LocalCluster:
    """Head plus ``nodes - 1`` joined nodes on 127.0.0.2.

    Args:
        nodes: nodes in all, the head included
        cpus_per_node: ``--num-cpus`` of each node
        object_store_bytes: ``--object-store-memory`` of each node
        env: extra environment of the nodes (their workers inherit it)
    """

    def __init__(self, nodes: int = 2, cpus_per_node: int = 1, object_store_bytes: int = 100_000_000,
                 env: dict[str, str] | None = None) -> None:
        self.nodes, self.cpus = nodes, cpus_per_node
        self.store = object_store_bytes
        self.temp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # short: Ray's socket paths have a limit
        self.port = _free_port()
        self.address = f"{IP}:{self.port}"
        self._env = {"RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0",
                     "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "STRUCTSPLAT_ALLOCATOR": "system",
                     **(env or {})}
        self._procs: list[subprocess.Popen] = []

    def env(self, **extra: str) -> dict[str, str]:
        """This process's environment plus what a driver of this cluster needs (the token)."""
        return {**os.environ, **self._env, **extra}

    def _start_node(self, head: bool) -> None:
        where = [f"--port={self.port}", "--include-dashboard=false"] if head else [f"--address={self.address}"]
        log = open(self.temp / f"node-{len(self._procs)}.log", "wb")
        cmd = [str(RAY), "start", *(["--head"] if head else []), "--block", *where,
               f"--node-ip-address={IP}", f"--num-cpus={self.cpus}", "--num-gpus=0",
               f"--object-store-memory={self.store}", f"--temp-dir={self.temp}", "--disable-usage-stats"]
        self._procs.append(subprocess.Popen(cmd, env=self.env(), stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True))
        log.close()

    def start(self, timeout: float = 120.0) -> LocalCluster:
        """Start the nodes and return when all of them are alive in the cluster."""
        try:
            self._start_node(head=True)
            deadline = time.monotonic() + timeout
            while True:
                with socket.socket() as s:
                    if s.connect_ex((IP, self.port)) == 0:
                        break
                self._check(deadline)
                time.sleep(0.2)
            for _ in range(self.nodes - 1):
                self._start_node(head=False)
            self.wait_for_nodes(self.nodes, timeout=max(1.0, deadline - time.monotonic()))
        except BaseException:
            self.stop()
            raise
        return self

    def _check(self, deadline: float) -> None:
        dead = [p for p in self._procs if p.poll() is not None]
        if dead or time.monotonic() > deadline:
            logs = "".join(p.read_text(errors="replace")[-1500:] for p in sorted(self.temp.glob("node-*.log")))
            raise RuntimeError(f"the Ray cluster did not start: {logs}")

    def wait_for_nodes(self, count: int, timeout: float = 120.0) -> None:
        """Return when ``count`` nodes are alive (asked by a short-lived driver process)."""
        code = ("import sys, time, ray\n"
                f"ray.init(address={self.address!r}, logging_level='ERROR', log_to_driver=False)\n"
                f"end = time.monotonic() + {timeout}\n"
                f"while sum(n['Alive'] for n in ray.nodes()) < {count}:\n"
                "    if time.monotonic() > end: sys.exit('nodes missing')\n"
                "    time.sleep(0.2)\n")
        result = subprocess.run([sys.executable, "-c", code], env=self.env(), capture_output=True, text=True,
                                timeout=timeout + 60)
        if result.returncode != 0:
            raise RuntimeError(f"the Ray cluster's {count} nodes did not come up: {result.stderr[-2000:]}")

    def add_node(self) -> None:
        """Join one more node (``nodes`` counts it)."""
        self._start_node(head=False)
        self.nodes += 1
        self.wait_for_nodes(self.nodes)

    def survivors(self) -> list[str]:
        """Command lines of processes still running that belong to this cluster (its temp dir or sessions)."""
        sessions = {p.pid for p in self._procs}
        found = []
        for proc in Path("/proc").iterdir():
            if not proc.name.isdigit():
                continue
            try:
                cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                sid = os.getsid(int(proc.name))
                state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
            except (OSError, ProcessLookupError, IndexError):
                continue
            if state != "Z" and (str(self.temp) in cmdline or sid in sessions):
                found.append(f"{proc.name} {cmdline[:160]}")
        return found

    def stop(self) -> None:
        """End every process of the cluster's sessions and remove its temporary folder."""
        for sig, wait in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 10.0)):
            for p in reversed(self._procs):
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
            end = time.monotonic() + wait
            while time.monotonic() < end and self.survivors():
                time.sleep(0.2)
            if not self.survivors():
                break
        for p in self._procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        shutil.rmtree(self.temp, ignore_errors=True)

    def __enter__(self) -> LocalCluster:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=2)
    parser.add_argument("--cpus-per-node", type=int, default=1)
    args = parser.parse_args()
    with LocalCluster(args.nodes, args.cpus_per_node) as cluster:
        print(f"RAY_AUTH_TOKEN={cluster.env()['RAY_AUTH_TOKEN']} structsplat batch ... --ray {cluster.address}",
              flush=True)
        try:
            signal.pause()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
