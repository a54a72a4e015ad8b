"""lmc_kornia.tune_malloc: glibc keeps freed memory, so fresh tensors stop costing page faults."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

from lmc_kornia import tune_malloc

_PROBE = """
import json, resource, sys, torch
from lmc_kornia import tune_malloc
from lmc_kornia.model.layers import NormActConv

unit = NormActConv(128, 128, 1e-3).eval()
x = torch.randn(1, 128, 2000)

def faults_per_call():
    # mean minor faults per call in each of 5 windows of 12 calls: a one-off heap growth (a fresh 1 MB
    # buffer faulted in once) lands in one or two windows, while giving memory back faults in every window
    with torch.no_grad():
        for _ in range(5):
            unit(x, None)
        means = []
        for _ in range(5):
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(12):
                unit(x, None)
            means.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 12)
    return means

before = faults_per_call()
applied = tune_malloc()
after = faults_per_call()
r = {"before": sum(before) / len(before), "applied": applied, "after": min(after), "windows": [before, after]}
print(json.dumps(r))
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_tune_malloc_removes_the_page_faults_of_fresh_tensors():
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES" and not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["applied"] is True
    # an IN -> BN -> ReLU -> Conv unit frees three 1 MB buffers per call: by default glibc hands
    # them back and the next call faults them in again (120-470 faults per call here, 90 in one CI
    # run); tuned, the quietest window has none (a CI run once failed on the 50-call mean: one-off
    # heap growths of 250 faults each)
    assert r["after"] <= 0.1 * r["before"] + 2, r


def test_tune_malloc_leaves_the_users_settings_and_checks_its_arguments(monkeypatch):
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.top_pad=1048576")
    assert tune_malloc() is False
    monkeypatch.delenv("GLIBC_TUNABLES")
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "1000000")
    assert tune_malloc() is False
    with pytest.raises(ValueError, match="trim_threshold_mib must be >= 1"):
        tune_malloc(trim_threshold_mib=0)
    with pytest.raises(ValueError, match=r"mmap_threshold_mib must be in \[1, 32\]"):
        tune_malloc(mmap_threshold_mib=64)


def test_torch_threads_follow_the_cpus_this_process_may_use(monkeypatch):
    # #27 item 7: torch sized its pool by the machine's cores, not by the CPUs granted
    import os

    import torch

    from lmc_kornia import runtime

    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    try:
        assert runtime.available_cpus() == 1
        torch.set_num_threads(2)
        assert runtime.match_threads_to_cpus() == 1
        monkeypatch.setenv("OMP_NUM_THREADS", "2")  # the user's choice is kept
        torch.set_num_threads(2)
        assert runtime.match_threads_to_cpus() == 2
    finally:
        torch.set_num_threads(before)
