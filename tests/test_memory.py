"""bp/memory.py: with the allocator tuned, the particle tracker's large per-frame tensors reuse freed heap
memory instead of page-faulting fresh mappings every frame (the reason for the tuning);
NEBP_MALLOC_TUNING=0 leaves the allocator alone."""

import os
import subprocess
import sys

import pytest

PROBE = """
import resource, torch
from nebp_lightning.bp import ClassParams, ClassTracker
from nebp_lightning.bp.memory import reuse_freed_memory
tuned = reuse_freed_memory()
g = torch.Generator().manual_seed(0)
truth = torch.cat([torch.rand(40, 2, generator=g, dtype=torch.float64) * 80 - 40,
                   torch.randn(40, 2, generator=g, dtype=torch.float64)], 1)
tracker = ClassTracker(ClassParams(num_particles=10_000), seed=0)
faults = 0
for k in range(12):
    z = truth.clone()
    z[:, :2] += truth[:, 2:] * 0.5 * k
    z = z + 0.3 * torch.randn(z.shape, generator=g, dtype=torch.float64)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    with torch.inference_mode():
        tracker.step(z, 0.5 * k)
    if k >= 4:  # steady state: 40 tracks of 10^4 particles (about 10 MB of particles)
        faults += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(int(tuned), faults)
"""


def probe(tuning: str) -> tuple[bool, int]:
    env = {**os.environ, "NEBP_MALLOC_TUNING": tuning}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    tuned, faults = out.stdout.split()
    return bool(int(tuned)), int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator tuning is Linux only")
def test_tracker_reuses_freed_memory_instead_of_page_faulting():
    tuned, faults = probe("1")
    untuned, faults_default = probe("0")
    assert tuned and not untuned
    # Measured: about 1e3 page faults over 8 steps tuned, 5e4 to 8e4 with glibc's defaults.
    assert faults * 10 < faults_default, (faults, faults_default)
