"""Batches drawn ahead in a background thread: the same batches, in the same order, as drawn in line."""

from __future__ import annotations

import threading

import pytest
import torch

from structsplat.train.config import load_config
from structsplat.train.loop import train
from structsplat.train.runtime import BatchPrefetch, prefetch_wanted, read_metrics


class _Recorder:
    def __init__(self, fail_at: int | None = None) -> None:
        self.calls: list[tuple[int, str]] = []
        self.fail_at = fail_at

    def __call__(self, i: int) -> str:
        self.calls.append((i, threading.current_thread().name))
        if i == self.fail_at:
            raise ValueError(f"scene {i} is broken")
        return f"batch {i}"


def test_the_announced_batch_is_drawn_in_the_background_and_the_rest_in_line():
    draw = _Recorder()
    batches = BatchPrefetch(draw)
    try:
        assert batches.get(0, 1) == "batch 0"
        assert batches.get(1, 2) == "batch 1"
        assert batches.get(5) == "batch 5"  # not the one announced (2): drawn now, once 2 has finished
        assert batches.get(6) == "batch 6"
    finally:
        batches.close()
    assert [i for i, _ in draw.calls] == [0, 1, 2, 5, 6]
    where = dict(draw.calls)
    assert where[0] == where[5] == where[6] == threading.current_thread().name
    assert where[1].startswith("structsplat-data") and where[2].startswith("structsplat-data")


def test_disabled_draws_every_batch_in_line_and_errors_reach_the_caller():
    draw = _Recorder()
    batches = BatchPrefetch(draw, enabled=False)
    assert [batches.get(i, i + 1) for i in range(3)] == ["batch 0", "batch 1", "batch 2"]
    assert [i for i, _ in draw.calls] == [0, 1, 2]
    assert {name for _, name in draw.calls} == {threading.current_thread().name}
    failing = BatchPrefetch(_Recorder(fail_at=1))
    try:
        assert failing.get(0, 1) == "batch 0"
        with pytest.raises(ValueError, match="scene 1 is broken"):
            failing.get(1, 2)
    finally:
        failing.close()


def test_a_run_trains_the_same_with_and_without_prefetch(tmp_path):
    runs = {}
    for prefetch in (True, False):
        cfg = load_config(None, [
            "model.preset=structsplat-small", "model.weights=random", "model.render_backend=cpu",
            "data.roots=[synthetic:0-99]", "data.gap=6", "data.num_targets=2", "data.synthetic_frames=12",
            f"data.prefetch={str(prefetch).lower()}", "loss.lpips=0", "loss.camera=1", "loss.depth_gt=1",
            "steps=3", "log_every=1", "ckpt_every=3", "device=cpu", "precision=fp32", "tensorboard=false",
            f"output_dir={tmp_path / str(prefetch)}"])
        torch.manual_seed(0)
        result = train(cfg, quiet=True)
        runs[prefetch] = ([{k: v for k, v in r.items() if k not in ("steps_per_s", "images_per_s")}
                           for r in read_metrics(tmp_path / str(prefetch))], result.model.state_dict())
    assert runs[True][0] == runs[False][0] and len(runs[True][0]) == 3
    for key, value in runs[True][1].items():
        torch.testing.assert_close(value, runs[False][1][key], rtol=0, atol=0, msg=key)


def test_by_default_batches_are_drawn_ahead_only_where_a_core_is_free():
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(cores)
        assert prefetch_wanted(None) is False and prefetch_wanted(True) is True
        torch.set_num_threads(1)
        assert prefetch_wanted(None) is (cores > 1) and prefetch_wanted(False) is False
    finally:
        torch.set_num_threads(threads)
