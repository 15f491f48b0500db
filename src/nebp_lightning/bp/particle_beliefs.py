"""The particle belief representation of `bp.step.bp_step` (the paper's implementation, Sec. IV-A)."""

from __future__ import annotations

import torch

from nebp_lightning.bp.kalman import birth_gaussian, class_kalman_prediction
from nebp_lightning.bp.memory import reuse_freed_memory
from nebp_lightning.bp.messages import LegacyMessages, gate, gated_messages, predicted_moments
from nebp_lightning.bp.models import MotionModel
from nebp_lightning.bp.noise import FreshNormals, NormalPool, generator_on
from nebp_lightning.bp.particles import (degenerate, gaussian_particles, mmse, moment_matched_redraw,
                                         posterior_weights, sample_birth_particles, systematic_resample)
from nebp_lightning.bp.po_set import PoSet, _PoFields
from nebp_lightning.bp.table import ClassTable
from nebp_lightning.data.frames import ClassDetections


class ParticleBeliefs:
    """Particle beliefs (the paper's implementation, Sec. IV-A): `num_particles` equally weighted particles
    per PO, stored in `particle_dtype` [N, d, P]; random numbers from `generator` (on the tracker's device),
    standard normals from a `bp.noise.NormalPool` of it (fresh draws with normal_pool=False). The steps of
    `bp_step` that depend on the representation: predict, legacy_messages, update, birth.

    Lazy births (lazy_births=True, `ClassParams.lazy_births`): a new PO keeps its Gaussian birth belief
    (`kalman.birth_gaussian`), predicted in closed form (`kalman.kalman_prediction`), until the frame it is
    first gated with a measurement; only then are its particles drawn (`materialise`), from that predicted
    Gaussian. The eager path's particles of such a PO are birth samples pushed through the linear-Gaussian
    motion model and never re-weighted (no gated pair, equal weights), i.e. i.i.d. samples of the same
    Gaussian: the lazy path is exact in distribution. Its estimate meanwhile is the Gaussian's mean (the
    expectation of the eager path's MMSE estimate), and the gate uses the Gaussian's exact moments."""

    def __init__(self, motion: MotionModel, num_particles: int, particle_dtype: torch.dtype,
                 generator: torch.Generator, normal_pool: bool = True, lazy_births: bool = True) -> None:
        reuse_freed_memory()  # see bp/memory.py: large per-frame tensors without page faults
        self.motion, self.num_particles, self.particle_dtype = motion, int(num_particles), particle_dtype
        self.normals = NormalPool(generator) if normal_pool else FreshNormals(generator)
        self.lazy_births = bool(lazy_births)

    @property
    def generator(self) -> torch.Generator:
        return self.normals.generator

    def reset(self) -> None:
        """Restart the pooled normals (the next draw redraws the pool from the generator)."""
        self.normals.reset()

    def empty(self, dtype: torch.dtype, device: torch.device) -> PoSet:
        d = self.motion.state_dim
        particles = torch.zeros(0, d, self.num_particles, dtype=self.particle_dtype, device=device)
        return PoSet(mean=torch.zeros(0, d, dtype=dtype, device=device),
                     covariance=torch.zeros(0, d, d, dtype=dtype, device=device),
                     slot=torch.zeros(0, dtype=torch.long, device=device), particles=particles,
                     **_PoFields.empty_fields(d, dtype, device))

    def to(self, device: torch.device) -> None:
        self.normals.to(generator_on(self.generator, device))

    def predict(self, pos: PoSet, cls: torch.Tensor, dt: float | torch.Tensor, table: ClassTable) -> None:
        """Every particle through the motion model with its class's driving noise, in place; the Gaussian of
        every lazy PO by the Kalman prediction with the same model. dt: a number, or one per class row [C]
        (`bp.scene_batch`)."""
        per_class = isinstance(dt, torch.Tensor)
        has = torch.nonzero(~pos.lazy).squeeze(1)
        if len(has):
            rows = pos.rows_in_use()  # free rows among them are predicted too (no gather)
            row_cls = torch.zeros(rows, dtype=torch.long, device=cls.device)
            row_cls[pos.slot[has]] = cls[has]
            self.motion.predict_particles(pos.particles[:rows], dt[row_cls] if per_class else dt, self.normals,
                                          noise_std=table.driving_std[row_cls])
        lazy = torch.nonzero(pos.lazy).squeeze(1)
        if len(lazy):
            mean, cov = class_kalman_prediction(pos.mean[lazy], pos.covariance[lazy], self.motion, dt, cls[lazy],
                                                table.driving_std)
            pos.mean, pos.covariance = pos.mean.index_copy(0, lazy, mean), pos.covariance.index_copy(0, lazy, cov)

    def materialise(self, pos: PoSet, index: torch.Tensor) -> None:
        """Particles for the lazy POs `index`, drawn from their Gaussian, in place (`PoSet.append_particles`)."""
        if not len(index):
            return
        mean, cov = pos.mean[index], pos.covariance[index]
        drawn, ok = gaussian_particles(mean, cov, self.num_particles, self.normals, self.particle_dtype)
        if not bool(ok.all()):  # numerically singular (extreme parameters): its marginal variances
            bad = torch.nonzero(~ok).squeeze(1)
            diagonal = torch.diag_embed(torch.diagonal(cov[bad], dim1=1, dim2=2))
            drawn[bad] = gaussian_particles(mean[bad], diagonal, self.num_particles, self.normals,
                                            self.particle_dtype)[0]
        pos.append_particles(index, drawn)

    def legacy_messages(self, pos: PoSet, cls: torch.Tensor, z: torch.Tensor, zcls: torch.Tensor,
                        table: ClassTable) -> tuple[LegacyMessages, torch.Tensor]:
        """(beta and the particle re-weighting of the gated pairs, the predicted MMSE estimate [N, d]).
        The gate of a particle PO uses its particles' moments, of a lazy PO its Gaussian's; the lazy POs
        with a gated pair are then materialised."""
        estimate, var = pos.mean.to(z.dtype), torch.diagonal(pos.covariance[:, :4, :4], dim1=1, dim2=2).to(z.dtype)
        has = torch.nonzero(~pos.lazy).squeeze(1)
        if len(has):
            rows, particles = pos.slot[has], pos.particles[:pos.rows_in_use()]
            row_estimate = mmse(particles, z.dtype)
            _, row_var = predicted_moments(particles, z.dtype, row_estimate)
            estimate, var = estimate.index_copy(0, has, row_estimate[rows]), var.index_copy(0, has, row_var[rows])
        pair_index = gate(estimate[:, :4], var, cls, z, zcls, table)
        gated = torch.unique_consecutive(pair_index[:, 0])
        self.materialise(pos, gated[pos.lazy[gated]])
        messages = gated_messages(pos.particles, estimate[:, :4], pos.existence, cls, z, pair_index, table, pos.slot)
        return messages, estimate

    def update(self, pos: PoSet, messages: LegacyMessages, p_legacy: torch.Tensor, cls: torch.Tensor,
               table: ClassTable, predicted_estimate: torch.Tensor) -> None:
        """Belief update of the legacy POs in place: existence and weights (`posterior_weights`), then new
        equally weighted particles: systematic resampling, or for a degenerate PO (effective sample size
        below rejuvenation_ess P) the redraw from its weighted moments (`moment_matched_redraw`, which
        replaces its resampling); MMSE estimates. The POs with gated pairs all have particles (see
        `legacy_messages`); a lazy PO keeps its predicted Gaussian."""
        existence, touched, weights = posterior_weights(messages.shape, messages.pair_index, p_legacy,
                                                        messages.missed_detection_share)
        pos.existence = existence
        # A PO without gated pairs keeps equal weights, and systematic resampling of equal weights is the
        # identity: only the POs with gated pairs get new particles (and new MMSE estimates).
        estimate = predicted_estimate
        if len(touched):
            estimate = estimate.clone()
            slot = pos.slot[touched]
            redraw = degenerate(weights, table.rejuvenation_ess[cls[touched]])
            if bool(redraw.any()):
                rows = torch.nonzero(redraw).squeeze(1)
                drawn, ok = moment_matched_redraw(torch.index_select(pos.particles, 0, slot[rows]),
                                                  weights[rows], self.normals)
                if not bool(ok.all()):  # a covariance that could not be factorised: that PO is resampled
                    rows, drawn = rows[ok], drawn[ok]
                    redraw[:] = False
                    redraw[rows] = True
                self._replace(pos, estimate, touched[rows], slot[rows], drawn)
            rows = torch.nonzero(~redraw).squeeze(1)
            if len(rows):
                before = torch.index_select(pos.particles, 0, slot[rows])
                self._replace(pos, estimate, touched[rows], slot[rows],
                              systematic_resample(before, weights[rows], self.generator))
        pos.estimate = estimate

    @staticmethod
    def _replace(pos: PoSet, estimate: torch.Tensor, index: torch.Tensor, slot: torch.Tensor,
                 particles: torch.Tensor) -> None:
        """The particles (rows `slot`) of the POs `index`, in place (a PO set's particles are its own tensor:
        `bp_step` shares them only between the PO sets before and after a step), and their MMSE estimates."""
        pos.particles.index_copy_(0, slot, particles)
        estimate[index] = mmse(particles, estimate.dtype)

    def birth(self, detections: ClassDetections, existence: torch.Tensor, zcls: torch.Tensor,
              table: ClassTable) -> PoSet:
        """New POs (identity -1 until named) with their birth belief (`birth_belief`): lazy (its Gaussian),
        or with particles drawn from it."""
        gain, var = table.birth_gain[zcls], table.birth_var[zcls]
        mean, cov = birth_gaussian(detections.z, gain, var)
        num, device = len(detections), detections.z.device
        if self.lazy_births:
            particles = torch.zeros(0, self.motion.state_dim, self.num_particles, dtype=self.particle_dtype,
                                    device=device)
            return PoSet(mean=mean, covariance=cov, slot=torch.full((num,), -1, dtype=torch.long, device=device),
                         particles=particles, **PoSet.new_fields(detections, existence, mean.clone()))
        particles = sample_birth_particles(detections.z, gain, var, self.num_particles, self.normals,
                                           self.particle_dtype)
        return PoSet(mean=mean, covariance=cov, slot=torch.arange(num, device=device), particles=particles,
                     **PoSet.new_fields(detections, existence, mmse(particles, detections.z.dtype)))
