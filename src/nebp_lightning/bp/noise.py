"""Standard normal draws for the particle backend: fresh ones, or slices of a pre-drawn pool.

At 10^4 particles per PO the particle tracker needs about 2 * 10^6 standard normals per frame (driving noise
of the prediction, 2 per particle; birth and redraw, 6 per particle), and drawing them was a third of its run
time (torch's normal_ on the CPU costs ~10 ns per number, a memory copy ~1 ns). `NormalPool` serves every
request as one contiguous slice of a pool of standard normals at a uniformly random offset, and redraws
1 / REUSE of what it serves (cyclically) before each request, so each pooled number is used about REUSE
times over its life, each time at an independent random place.

Why the proposal stays valid: every served number is a standard normal, and the numbers of one request
are distinct pool entries, i.i.d. N(0, 1): the noise of every particle of every PO in one step is exactly
what fresh draws give. Between requests the offsets are independent and uniform, so a particle's noise
in two steps (or two POs' noises) coincide only when the two slices overlap at that very position
(probability ~ 1 / pool size per pair); the pool holds at least 2 (at first 4) requests' worth. `tests/test_noise.py`
checks the moments, normality and the independence of consecutive requests, and that a cloud predicted for
many steps with pooled noise has the Kalman prediction's covariance. A served slice is read-only (a view
of the pool), valid until the next request. `generator_on` puts a belief backend's random stream on a device.
"""

from __future__ import annotations

import math

import torch

REUSE = 8  # each pooled number is used about this often before it is redrawn
MIN_POOL = 1 << 16


class FreshNormals:
    """Standard normals drawn from `generator` for every request (torch.randn)."""

    def __init__(self, generator: torch.Generator | None) -> None:
        self.generator = generator

    def reset(self) -> None:
        """Forget any pooled numbers (the next request starts from the generator's state alone)."""

    def to(self, generator: torch.Generator) -> None:
        self.generator = generator
        self.reset()

    def draw(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """[*shape] standard normals (read-only: do not modify them in place)."""
        return torch.randn(shape, dtype=dtype, device=device, generator=self.generator)


class NormalPool(FreshNormals):
    """Standard normals served as slices of a pool (module docstring). The pool is drawn from `generator`
    on first use after `reset()` (the tracker's `rng_state` / `set_rng_state`), so a run restored from the
    generator's state repeats."""

    def __init__(self, generator: torch.Generator | None, reuse: int = REUSE) -> None:
        super().__init__(generator)
        self.reuse = int(reuse)
        self.pool: torch.Tensor | None = None
        self._next = 0

    def reset(self) -> None:
        self.pool, self._next = None, 0

    def draw(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        n = math.prod(shape)
        pool = self.pool
        if pool is None or pool.dtype != dtype or pool.device != torch.device(device) or 2 * n > len(pool):
            size = max(MIN_POOL, 4 * n)
            self.pool = pool = torch.randn(size, dtype=dtype, device=device, generator=self.generator)
            self._next = 0
        else:
            self._refresh(math.ceil(n / self.reuse))
        start = int(torch.randint(0, len(pool) - n + 1, (1,), device=device, generator=self.generator))
        return pool[start:start + n].view(shape)

    def _refresh(self, count: int) -> None:
        """Redraw the next `count` pooled numbers, cyclically."""
        pool, start = self.pool, self._next
        first = min(count, len(pool) - start)
        pool[start:start + first].normal_(generator=self.generator)
        if count > first:
            pool[:count - first].normal_(generator=self.generator)
        self._next = (start + count) % len(pool)


def normal_source(noise: FreshNormals | torch.Generator | None) -> FreshNormals:
    """A normal source from a source, a generator or None (torch's default generator): fresh draws."""
    return noise if isinstance(noise, FreshNormals) else FreshNormals(noise)


def generator_on(generator: torch.Generator, device: torch.device | str) -> torch.Generator:
    """`generator` itself on its device; on another one a new generator with its initial seed (a CUDA
    stream is not the CPU's anyway)."""
    device = torch.device(device)
    if generator.device.type == device.type:
        return generator
    return torch.Generator(device=device).manual_seed(generator.initial_seed())

