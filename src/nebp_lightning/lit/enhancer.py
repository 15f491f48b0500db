"""The networks (NEBP+ or NEBP) as the tracker's enhancement hook (paper Sec. III-C), frame by frame.

`FrameEnhancer` builds the per-class hooks of one frame: the PO features (MMSE estimate after prediction,
box stored at birth, BEV patch of the previous frame at the previous estimate, eq. D1), the measurement
features (the measurement, its box, its BEV patch of the current frame, eq. D2), the networks' coefficients
and the enhanced messages. With `record=True` it keeps what the losses need. `EnhancerFactory` gives the hooks
of each frame of a tracked split (remembering the previous sample of the scene).

The shape and heat features of every class of a frame are encoded in one batch before the hooks run
(`prepare`, called by `MultiClassTracker.step` once every class has its messages): one call on all patches
is much cheaper than one per class. Only the POs inside the gate of some measurement get a patch: the
networks read a PO's shape and heat in its gated pairs only, so the others' rows are left at zero (every PO
gets one when the affinity coefficient is scored on every pair, `model.networks.affinity.pairs=all`). The
measurements' patches of a sample (fixed detections) are kept across epochs in a `PatchCache`.

Networks that treat every pair and measurement on its own (`all_classes_at_once`, NEBP+) get the `joint`
hook as well: `MultiClassTracker` then steps all classes as one `bp_step` and calls the networks once per
frame on the stacked classes; the records are each class's view of that step, as the per-class hooks leave
them (equal up to float rounding, `tests/test_enhancer.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from nebp_lightning.bp.tracker import MultiClassTracker, StepContext
from nebp_lightning.data.bev import BevSource, MapBev, NoBev, PatchCache, SyntheticBev
from nebp_lightning.data.bev.store import BevStore, is_bev_store
from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.base import Enhanced, EnhancementNetworks
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures, class_indices


def make_bev_source(bev: str | None, dataroot: str | Path | None) -> BevSource:
    """The BEV source of a data config: 'synthetic' (rendered from the generated world), 'none'/None, a BEV
    store (a directory with a meta.json, data/bev/store.py) or a directory of per-sample maps."""
    if bev in (None, "none", "None", ""):
        return NoBev()
    if bev == "synthetic":
        if dataroot is None:
            raise ConfigError("data.bev=synthetic needs the synthetic data root")
        return SyntheticBev(dataroot)
    return BevStore(bev) if is_bev_store(bev) else MapBev(bev)


def check_patch_size(networks, bev: BevSource, bev_name: str | None) -> None:
    """A ConfigError, before any patch is read, when the BEV encoder reads patches of another side than the BEV
    source cuts (a store's patch_size is fixed when it is written, scripts/export_bev.py --patch-size)."""
    encoder = getattr(networks, "encoder", None)
    sides = {enc.patch_size for enc in (getattr(encoder, "shape", None), getattr(encoder, "heat", None)) if enc}
    if bev.has_features and sides and bev.patch_size not in sides:
        raise ConfigError(f"data.bev={bev_name}: its patches are {bev.patch_size} x {bev.patch_size} cells, the BEV "
                          f"encoder reads {min(sides)} x {min(sides)} (model.networks.encoder.patch_size): set "
                          f"model.networks.encoder.patch_size={bev.patch_size} to train on it, or give maps cut at "
                          f"the checkpoint's patch size")


@dataclass
class Record:
    """One class in one frame: what the hook saw and what the networks said."""

    class_name: str
    context: StepContext
    out: Enhanced
    frame_pos: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None  # every class's legacy POs of the
    # step (predicted position [I, 2], existence [I], class index [I]); None from a per-class step


def _as_dtype(detections: ClassDetections, dtype: torch.dtype) -> ClassDetections:
    return ClassDetections(**{k: (v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
                              for k, v in vars(detections).items()})


class FrameHooks(dict):
    """{class: hook} of one frame, with the frame's `prepare` (`MultiClassTracker.step` calls it first) and,
    for networks that see every class at once, `joint`: the hook of a step of all classes."""

    def __init__(self, hooks: dict, prepare, joint=None) -> None:
        super().__init__(hooks)
        self.prepare, self.joint = prepare, joint


class FrameEnhancer:
    """Per-class enhancement hooks for one frame (sample_token) following prev_sample_token; patch_cache
    keeps the measurements' BEV patches across frames and epochs."""

    def __init__(self, networks: EnhancementNetworks, bev: BevSource, sample_token: str,
                 prev_sample_token: str | None, record: bool = False, patch_cache: PatchCache | None = None) -> None:
        self.networks, self.bev, self.patch_cache = networks, bev, patch_cache
        self.sample_token, self.prev_sample_token = sample_token, prev_sample_token
        self.records: list[Record] | None = [] if record else None
        parameter = next(iter(networks.parameters()), None)
        self.dtype = parameter.dtype if parameter is not None else torch.float32
        self.device = parameter.device if parameter is not None else torch.device("cpu")
        self._encoded: dict[str, tuple] = {}

    @property
    def uses_bev(self) -> bool:
        return self.networks.encoder is not None and self.bev.has_features

    def _patches(self, sample_token: str | None, xy: torch.Tensor, cached: bool = False):
        """(shape, heat) BEV patches at xy, on the networks' device (the BEV source reads them on the CPU);
        cached: through the patch cache (the measurements of a sample)."""
        if sample_token is None or len(xy) == 0:  # no previous frame (scene start): no legacy PO needs one
            size, device = self.bev.patch_size, self.device
            return (torch.zeros(len(xy), self.bev.shape_channels, size, size, device=device),
                    torch.zeros(len(xy), self.bev.heat_channels, size, size, device=device))
        xy = xy.detach().to("cpu", torch.float32)
        source = self.patch_cache if cached and self.patch_cache is not None else self.bev
        shape, heat = source.patches(sample_token, xy)
        return shape.to(self.device), heat.to(self.device)

    def _encode_at(self, po_xy: torch.Tensor, meas_xy: torch.Tensor, classes: torch.Tensor):
        """(shape, heat) features of POs at po_xy (previous frame) followed by measurements at meas_xy (this
        frame, through the patch cache), encoded in one batch; classes: the tracking class of each row."""
        po_shape, po_heat = self._patches(self.prev_sample_token, po_xy)
        meas_shape, meas_heat = self._patches(self.sample_token, meas_xy, cached=True)
        return self.networks.encode(torch.cat([po_shape, meas_shape]), torch.cat([po_heat, meas_heat]), classes)

    def prepare(self, contexts: dict[str, StepContext]) -> None:
        """Encode the BEV patches of every class's gated POs (previous frame, at their estimate there) and
        measurements (this frame) at once."""
        if not self.uses_bev or not contexts:
            return
        names = list(contexts)
        rows = {n: self._patch_rows(contexts[n].pair_mask) for n in names}
        po_xy = torch.cat([contexts[n].legacy.estimate[rows[n], :2] for n in names])
        meas_xy = torch.cat([contexts[n].detections.z[:, :2] for n in names])
        counts = [len(rows[n]) for n in names] + [len(contexts[n].detections) for n in names]
        classes = torch.cat([class_indices(name, count, self.device) for name, count in zip(names + names, counts)])
        shape, heat = self._encode_at(po_xy, meas_xy, classes)
        split = lambda t: t.split(counts) if t is not None else [None] * len(counts)  # noqa: E731
        shapes, heats = split(shape), split(heat)
        k = len(names)
        for i, name in enumerate(names):
            size = len(contexts[name].legacy)
            self._encoded[name] = (_rows(shapes[i], rows[name], size), _rows(heats[i], rows[name], size),
                                   shapes[k + i], heats[k + i])

    def _patch_rows(self, pair_mask: torch.Tensor) -> torch.Tensor:
        """The legacy POs whose BEV patches the networks read: those with a gated pair, every PO when the
        affinity coefficient is scored on every pair of a class (`EnhancementNetworks.affinity_pairs`)."""
        if self.networks.affinity_pairs == "all":
            return torch.arange(pair_mask.shape[0], device=pair_mask.device)
        return torch.nonzero(pair_mask.any(1)).squeeze(1)

    def _features(self, class_name: str, ctx: StepContext):
        """(po shape, po heat, measurement shape, measurement heat) of a class, None where a feature is off."""
        if not self.uses_bev:
            return None, None, None, None
        if class_name in self._encoded:
            return self._encoded[class_name]
        po = self.networks.encode(*self._patches(self.prev_sample_token, ctx.legacy.estimate[:, :2]),
                                  class_indices(class_name, len(ctx.legacy), self.device))
        meas = self.networks.encode(*self._patches(self.sample_token, ctx.detections.z[:, :2], cached=True),
                                    class_indices(class_name, len(ctx.detections), self.device))
        return (*po, *meas)

    def hook(self, class_name: str):
        def enhance(ctx: StepContext) -> tuple[torch.Tensor, torch.Tensor]:
            po_shape, po_heat, meas_shape, meas_heat = self._features(class_name, ctx)
            po = PoFeatures(motion=ctx.predicted_estimate[:, :4].detach().to(self.dtype),
                            box=ctx.legacy.birth_box.to(self.dtype), shape=po_shape, heat=po_heat,
                            existence=ctx.legacy.existence.detach())  # one class: no class_index needed
            meas = MeasurementFeatures.from_detections(_as_dtype(ctx.detections, self.dtype), shape=meas_shape,
                                                       heat=meas_heat, class_name=class_name)
            out = self.networks(ctx.messages.beta, ctx.xi, po, meas, ctx.pair_mask)
            if self.records is not None:
                self.records.append(Record(class_name, ctx, out))
            return out.beta_enh, out.xi_enh

        return enhance

    def joint_hook(self, ctx: StepContext, cls: torch.Tensor, zcls: torch.Tensor, names) -> tuple[torch.Tensor,
                                                                                                  torch.Tensor]:
        """The hook of a step of all classes (`JointEnhance`): the networks on the stacked POs and measurements
        (the gate pairs only POs and measurements of one class); with record=True one Record per class with
        measurements, each class's view of the step, as the per-class hooks would have left."""
        classes = torch.tensor([TRACKING_CLASSES.index(name) for name in names], dtype=torch.long,
                               device=self.device)
        po_class, meas_class = torch.index_select(classes, 0, cls), torch.index_select(classes, 0, zcls)
        po_shape = po_heat = meas_shape = meas_heat = None
        if self.uses_bev:
            rows = self._patch_rows(ctx.pair_mask)
            shape, heat = self._encode_at(torch.index_select(ctx.legacy.estimate, 0, rows)[:, :2],
                                          ctx.detections.z[:, :2],
                                          torch.cat([torch.index_select(po_class, 0, rows), meas_class]))
            split = lambda t: (None, None) if t is None else t.split([len(rows), len(ctx.detections)])  # noqa: E731
            (po_shape, meas_shape), (po_heat, meas_heat) = split(shape), split(heat)
            po_shape, po_heat = _rows(po_shape, rows, len(ctx.legacy)), _rows(po_heat, rows, len(ctx.legacy))
        po = PoFeatures(motion=ctx.predicted_estimate[:, :4].detach().to(self.dtype),
                        box=ctx.legacy.birth_box.to(self.dtype), shape=po_shape, heat=po_heat,
                        existence=ctx.legacy.existence.detach(), class_index=po_class)
        meas = MeasurementFeatures.from_detections(_as_dtype(ctx.detections, self.dtype), shape=meas_shape,
                                                   heat=meas_heat)
        meas.class_index = meas_class
        out = self.networks(ctx.messages.beta, ctx.xi, po, meas, ctx.pair_mask)
        if self.records is not None:
            frame_pos = (po.motion[:, :2], po.existence, po_class)
            for k, name in enumerate(names):
                cols = torch.nonzero(zcls == k).squeeze(1)
                if not len(cols):  # a class without measurements: its hook is never called
                    continue
                rows = torch.nonzero(cls == k).squeeze(1)
                view = ctx.view(rows, cols)
                pick = lambda t: None if t is None else torch.index_select(t, 0, cols)  # noqa: E731
                self.records.append(Record(name, view, Enhanced(
                    torch.index_select(torch.index_select(out.beta_enh, 0, rows), 1,
                                       torch.cat([cols.new_zeros(1), cols + 1])),
                    pick(out.xi_enh), torch.index_select(torch.index_select(out.f_rho, 0, rows), 1, cols),
                    pick(out.f_omega), pick(out.f_omega_logit),
                    None if out.f_rho_missed is None else torch.index_select(out.f_rho_missed, 0, rows)), frame_pos))
        return out.beta_enh, out.xi_enh

    def hooks(self, class_names) -> FrameHooks:
        """The hooks of the classes, with `prepare` (which encodes the BEV features of all classes in one batch)
        and, for networks that take every class at once (`EnhancementNetworks.all_classes_at_once`), the
        joint hook."""
        joint = self.joint_hook if self.networks.all_classes_at_once else None
        return FrameHooks({name: self.hook(name) for name in class_names}, self.prepare, joint)


def _rows(encoded: torch.Tensor | None, rows: torch.Tensor, size: int) -> torch.Tensor | None:
    """[size, D]: the encoded features at `rows`, zero elsewhere (POs outside every gate: never read)."""
    if encoded is None:
        return None
    return encoded.new_zeros(size, encoded.shape[1]).index_copy(0, rows, encoded)


def frame_hooks(networks: EnhancementNetworks, bev: BevSource, frame, prev_sample_token: str | None,
                record: bool = False, patch_cache: PatchCache | None = None) -> FrameEnhancer:
    """A FrameEnhancer for `frame` (its `hooks` encode the BEV features of all classes in one batch)."""
    return FrameEnhancer(networks, bev, frame.sample_token, prev_sample_token, record=record,
                         patch_cache=patch_cache)


class EnhancerFactory:
    """`enhance_for(frame)` for `track_scenes`: the per-class hooks of each frame, remembering the previous
    sample of the same scene (a PO's BEV patch is taken in the previous frame)."""

    def __init__(self, networks: EnhancementNetworks, bev: BevSource, tracker: MultiClassTracker,
                 patch_cache: PatchCache | None = None, record: bool = False) -> None:
        self.networks, self.bev, self.tracker, self.patch_cache = networks, bev, tracker, patch_cache
        self.record = record
        self._scene, self._prev = None, None
        self.last: FrameEnhancer | None = None  # the last frame's enhancer (its records with record=True)

    def __call__(self, frame) -> dict:
        if frame.scene_token != self._scene:
            self._scene, self._prev = frame.scene_token, None
        self.last = frame_hooks(self.networks, self.bev, frame, self._prev, record=self.record,
                                patch_cache=self.patch_cache)
        self._prev = frame.sample_token
        return self.last.hooks(self.tracker.trackers)
