"""bp/memory.py: with the allocator tuned, a large tensor freed and allocated again costs no page faults
(the reason the particle tracker tunes it); NEBP_MALLOC_TUNING=0 leaves the allocator alone."""

import os
import subprocess
import sys

import pytest

PROBE = """
import resource, sys, torch
from nebp_lightning.bp.memory import reuse_freed_memory
tuned = reuse_freed_memory()
faults = []
for _ in range(4):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.empty(24 * 2**20 // 4).fill_(1.0)  # 24 MiB, as the particles of ~100 POs x 10^4 particles
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    del x
print(int(tuned), faults[-1])
"""


def probe(tuning: str) -> tuple[bool, int]:
    env = {**os.environ, "NEBP_MALLOC_TUNING": tuning}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    tuned, faults = out.stdout.split()
    return bool(int(tuned)), int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator tuning is Linux only")
def test_freed_large_tensors_are_reused_without_page_faults():
    tuned, faults = probe("1")
    assert tuned and faults < 100, faults
    untuned, faults_default = probe("0")
    # 24 MiB are 6144 pages: glibc's default maps them afresh (page-faulting every one) at each allocation.
    assert not untuned and faults_default > 1000, faults_default
