"""The CPU thread count of extraction calls: chosen from measured speed, following the machine's load."""

from __future__ import annotations

import copy

import numpy as np
import torch

from glfeat import threads
from glfeat.threads import ThreadChooser


def run(chooser: ThreadChooser, calls: int, cost: dict[int, float], most: int = 2) -> list[int]:
    """``calls`` calls that each take ``cost[n]`` seconds per pixel with n threads; the counts chosen."""
    chosen = []
    for _ in range(calls):
        n = chooser.choose(most)
        chooser.record(n, cost[n], 1, most)
        chosen.append(n)
    return chosen


def test_the_faster_count_runs_and_the_other_is_tried_less_and_less():
    chooser = ThreadChooser()
    chosen = run(chooser, 600, {2: 1.0, 1: 1.4})  # idle machine: two threads are faster
    assert chosen[:2] == [2, 1]  # both measured first
    tries = [i for i, n in enumerate(chosen) if n == 1][1:]
    assert len(tries) <= 8, "the tries of one thread space out while two stay faster"
    assert np.all(np.diff(tries) >= threads.FIRST_PROBE)
    assert chosen.count(2) >= 590


def test_a_competing_process_moves_the_calls_to_one_thread_and_back():
    chooser = ThreadChooser()
    run(chooser, 50, {2: 1.0, 1: 1.4})
    busy = run(chooser, 300, {2: 7.0, 1: 1.5})  # another process holds a core: two threads stall
    assert busy[:3].count(2) <= 2 and busy[10:].count(2) <= 10
    assert busy.count(1) >= 280
    quiet = run(chooser, 2 * threads.LAST_PROBE + 50, {2: 1.0, 1: 1.4})  # the load has gone
    assert quiet[-50:].count(2) >= 45


def test_one_thread_process_is_left_alone():
    chooser = ThreadChooser()
    assert run(chooser, 5, {1: 1.0}, most=1) == [1] * 5
    assert chooser.costs == {}


def test_a_call_restores_the_threads_and_is_timed(random_model, photo_small):
    before = torch.get_num_threads()
    model = copy.deepcopy(random_model)  # a copy keeps working (its chooser gets a new lock)
    model.thread_chooser = ThreadChooser()
    model.extract(photo_small, max_keypoints=100)
    model.extract(photo_small, max_keypoints=100)
    assert torch.get_num_threads() == before
    assert set(model.thread_chooser.costs) == ({before, 1} if before > 1 else set())
    model.cpu_threads = 1
    model.extract(photo_small, max_keypoints=100)
    assert torch.get_num_threads() == before
