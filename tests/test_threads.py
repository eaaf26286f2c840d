"""One thread budget for every compute pool, and passive OpenMP waits by default."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import faiss
import torch

from mapdb import threads


def test_apply_sizes_every_pool():
    before = (torch.get_num_threads(), cv2.getNumThreads(), faiss.omp_get_max_threads())
    try:
        assert threads.apply(1) == 1 and threads.in_use() == 1
        assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
        assert faiss.omp_get_max_threads() == 1
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])
        faiss.omp_set_num_threads(before[2])


def test_default_leaves_a_core_and_obeys_the_environment(monkeypatch):
    monkeypatch.delenv("MAPDB_THREADS", raising=False)
    assert threads.default_threads() == max(1, threads.available_cores() - 1)
    monkeypatch.setenv("MAPDB_THREADS", "3")
    assert threads.default_threads() == 3
    monkeypatch.setenv("MAPDB_THREADS", "zero")
    assert threads.default_threads() == max(1, threads.available_cores() - 1)


def test_importing_mapdb_makes_idle_workers_sleep():
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    code = "import os, mapdb; print(os.environ.get('OMP_WAIT_POLICY'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True).stdout.strip()
    assert out == "PASSIVE"
    env["OMP_WAIT_POLICY"] = "ACTIVE"  # an explicit setting wins
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True).stdout.strip()
    assert out == "ACTIVE"
