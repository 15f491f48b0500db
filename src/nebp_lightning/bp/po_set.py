"""The belief state between time steps: the PO sets, and the `Tracks` a step reports of them.

`_PoFields` are the fields every PO set has besides its belief representation (existence, identities, the
box attributes, the estimate, the misses), with the generic select / concatenate / move over them; `PoSet`
adds the particle backend's beliefs (`bp.particle_beliefs.ParticleBeliefs`), `bp.gaussian.GaussianPoSet` the
Gaussian backend's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from nebp_lightning.data.frames import ClassDetections


@dataclass
class _PoFields:
    """What every PO set has besides its belief representation: existence [N] (may carry gradients),
    identities [N], the box stored at birth [N, 3] (box feature of the affinity network), the attributes of
    the detection that last updated the PO (size, height, yaw, score: what a submitted box shows), the
    estimate [N, d] of the last update (a PO's BEV patch is taken there, paper eq. (D1)) and misses [N], the
    number of consecutive steps since a detection last updated the PO (0 in a step that updates it; what
    the output policy decays a coasted PO's score by). Generic length / select / concatenate / move over all
    the tensor fields of a PO-set dataclass."""

    existence: torch.Tensor
    ids: torch.Tensor
    birth_box: torch.Tensor
    size: torch.Tensor
    height: torch.Tensor
    yaw: torch.Tensor
    score: torch.Tensor
    estimate: torch.Tensor
    misses: torch.Tensor

    @staticmethod
    def empty_fields(state_dim: int, dtype: torch.dtype, device: torch.device | str) -> dict[str, torch.Tensor]:
        """These fields for zero POs."""
        z = lambda *s, dtype=dtype: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
        return dict(existence=z(0), ids=z(0, dtype=torch.long), birth_box=z(0, 3), size=z(0, 3), height=z(0),
                    yaw=z(0), score=z(0), estimate=z(0, state_dim), misses=z(0, dtype=torch.long))

    @staticmethod
    def new_fields(detections: ClassDetections, existence: torch.Tensor, estimate: torch.Tensor
                   ) -> dict[str, torch.Tensor]:
        """These fields for POs born at `detections` (identity -1 until named). The box fields are the
        detections' tensors, not copies (birth_box and size one tensor): no step writes a PO field in place."""
        num, device = len(detections), detections.z.device
        return dict(existence=existence, ids=torch.full((num,), -1, dtype=torch.long, device=device),
                    birth_box=detections.size, size=detections.size, height=detections.height,
                    yaw=detections.yaw, score=detections.score, estimate=estimate,
                    misses=torch.zeros(num, dtype=torch.long, device=device))

    def __len__(self) -> int:
        return int(self.existence.shape[0])

    def to(self, device: torch.device | str):
        """These POs on `device` (self when they are there already)."""
        if self.existence.device == torch.device(device):
            return self
        return type(self)(*(getattr(self, f).to(device) for f in self.__dataclass_fields__))

    def select(self, index: torch.Tensor | slice, share: bool = False):
        """The POs picked by an index tensor, a boolean mask or a slice, every field copied (a slice: viewed;
        share: what a caller that discards self allows, see `PoSet.select`)."""
        if isinstance(index, slice):
            return type(self)(*(getattr(self, f)[index] for f in self.__dataclass_fields__))
        if index.dtype == torch.bool:
            index = torch.nonzero(index).squeeze(1)
        return type(self)(*(torch.index_select(getattr(self, f), 0, index) for f in self.__dataclass_fields__))

    @classmethod
    def cat(cls, parts: Sequence):
        return cls(*(torch.cat([getattr(p, f) for p in parts]) for f in parts[0].__dataclass_fields__))

    def select_cat(self, keep: torch.Tensor, new):
        """self.select(keep) followed by cat with new, copying every field once (particles are large); fields
        that are one tensor in both (the Gaussian backend's mean and estimate) stay one tensor."""
        out, done = [], {}
        for f in self.__dataclass_fields__:
            a, b = getattr(self, f), getattr(new, f)
            key = (id(a), id(b))
            if key in done:
                out.append(done[key])
                continue
            if a.numel() < 2**16 or a.requires_grad or b.requires_grad:  # small: fewer operations win
                value = torch.cat([torch.index_select(a, 0, keep), b])
            else:
                value = a.new_empty((len(keep) + b.shape[0], *a.shape[1:]))
                torch.index_select(a, 0, keep, out=value[: len(keep)])
                value[len(keep):] = b
            done[key] = value
            out.append(value)
        return type(self)(*out)


@dataclass
class PoSet(_PoFields):
    """The POs with particle beliefs; the other fields those of every PO set (`_PoFields`).

    A PO holds either particles or, while lazy (a new PO not yet gated, `ParticleBeliefs`), a Gaussian
    belief: mean [N, d] and covariance [N, d, d] (stale in the rows of particle POs). The particles live in
    a buffer particles [C, d, P] (component-major, equal weights): slot [N] names each PO's row (-1: lazy).
    The buffer has spare rows, so that POs get particles (`append_particles`) and are pruned (`select`)
    without copying everyone's: rows no slot names are free, and the rows in use are those below
    `rows_in_use()`. The estimate is the MMSE estimate: the particles' mean or the Gaussian's."""

    mean: torch.Tensor
    covariance: torch.Tensor
    slot: torch.Tensor
    particles: torch.Tensor

    PER_PO = ("existence", "ids", "birth_box", "size", "height", "yaw", "score", "estimate", "misses", "mean",
              "covariance", "slot")

    @property
    def lazy(self) -> torch.Tensor:
        """[N] bool: the POs without particles (Gaussian beliefs)."""
        return self.slot < 0

    def rows_in_use(self) -> int:
        """1 + the highest row of the buffer a PO holds (the rows a pass over every particle must cover)."""
        return int(self.slot.max()) + 1 if len(self.slot) else 0

    def particles_of(self, index: torch.Tensor) -> torch.Tensor:
        """The particles [n, d, P] of the POs `index` (an index tensor or a boolean mask), which must have them."""
        slot = self.slot[index]
        if bool((slot < 0).any()):
            raise ValueError("particles_of: lazy POs have no particles yet (ParticleBeliefs.materialise draws them)")
        return torch.index_select(self.particles, 0, slot)

    def append_particles(self, index: torch.Tensor, particles: torch.Tensor) -> None:
        """Give the lazy POs `index` these particles [n, d, P], in place: written into spare rows of the buffer,
        or (none left) the buffer's particles in use compacted into a new one of twice the size needed."""
        start = self.rows_in_use()
        if start + len(index) > len(self.particles):
            live = int((self.slot >= 0).sum())
            self._compact(2 * (live + len(index)))
            start = live
        self.particles[start:start + len(index)] = particles
        self.slot = self.slot.index_copy(0, index, torch.arange(start, start + len(index), device=index.device))

    def _compact(self, capacity: int) -> None:
        """The particles of the POs that have them copied to rows 0, 1, ... (in PO order) of a new buffer."""
        has = torch.nonzero(self.slot >= 0).squeeze(1)
        particles = self.particles.new_zeros((capacity, *self.particles.shape[1:]))
        torch.index_select(self.particles, 0, self.slot[has], out=particles[:len(has)])
        self.particles = particles
        self.slot = self.slot.index_copy(0, has, torch.arange(len(has), device=has.device))

    def select(self, index: torch.Tensor | slice, share: bool = False) -> "PoSet":
        """The POs picked by an index tensor, a boolean mask or a slice, with the particles of those that have
        them (copied; share: in the same buffer, unless most of its rows in use would be free: for a caller
        that discards self)."""
        if isinstance(index, slice):
            index = torch.arange(len(self), device=self.slot.device)[index]
        elif index.dtype == torch.bool:
            index = torch.nonzero(index).squeeze(1)
        out = PoSet(particles=self.particles, **{f: torch.index_select(getattr(self, f), 0, index)
                                                 for f in self.PER_PO})
        live = int((out.slot >= 0).sum())
        if not share:
            out._compact(live)
        elif 2 * live < out.rows_in_use():
            out._compact(2 * live)
        return out

    @classmethod
    def cat(cls, parts: Sequence["PoSet"]) -> "PoSet":
        """The POs of all parts in order, their particles copied into one buffer without spare rows."""
        parts = [p.select(slice(None)) for p in parts]  # compacted: rows 0.. in use
        offsets = [0]
        for p in parts[:-1]:
            offsets.append(offsets[-1] + len(p.particles))
        fields = {f: torch.cat([getattr(p, f) for p in parts]) for f in cls.PER_PO if f != "slot"}
        slot = torch.cat([torch.where(p.slot >= 0, p.slot + o, -1) for p, o in zip(parts, offsets)])
        return PoSet(slot=slot, particles=torch.cat([p.particles for p in parts]), **fields)

    def select_cat(self, keep: torch.Tensor, new: "PoSet") -> "PoSet":
        """self.select(keep) followed by cat with new (bp_step's pruning and birth: self and new are
        discarded, so the buffer is kept and only new particles are written)."""
        kept = self.select(keep, share=True)
        fields = {f: torch.cat([getattr(kept, f), getattr(new, f)]) for f in self.PER_PO if f != "slot"}
        out = PoSet(slot=torch.cat([kept.slot, torch.full_like(new.slot, -1)]), particles=kept.particles, **fields)
        has = torch.nonzero(new.slot >= 0).squeeze(1)
        if len(has):
            out.append_particles(len(kept) + has, torch.index_select(new.particles, 0, new.slot[has]))
        return out


@dataclass
class Tracks:
    """What the tracker reports after a step: every kept PO, with `declared` = existence > T_dec and `misses`
    the consecutive steps since a detection last updated it."""

    ids: torch.Tensor
    state: torch.Tensor
    existence: torch.Tensor
    declared: torch.Tensor
    size: torch.Tensor
    height: torch.Tensor
    yaw: torch.Tensor
    score: torch.Tensor
    misses: torch.Tensor

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def only_declared(self) -> "Tracks":
        return Tracks(*(getattr(self, f)[self.declared] for f in self.__dataclass_fields__))
