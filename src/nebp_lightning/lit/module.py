"""`NebpPlusModule`: the NEBP+ networks in the loop of the BP tracker, trained with L_A and L_F (`lit.objective`).

A training step unrolls the tracker over a window of consecutive frames (all classes) with the networks'
enhancement hook in the loop; the beliefs are carried from one window to the next of the same scene and
detached in between (truncated backpropagation); gradients flow through the enhanced messages and every
data-association iteration into the existence probabilities, never through resampling or the labels.
Validation tracks whole scenes, writes the official submission, and logs the devkit's metrics and the networks'
diagnostics (`lit.diagnostics`); `lit.checkpoint.load_module` rebuilds a trained module from its checkpoint.
"""

from __future__ import annotations

import logging
import math
import random
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from lightning import LightningModule
from lightning.pytorch.trainer.states import TrainerFn

from nebp_lightning.bp.params import ClassParams
from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.components import build, config_of
from nebp_lightning.data.bev import DEFAULT_HEAT_LAYOUT, BevSource, NoBev, PatchCache
from nebp_lightning.data.datamodule import SceneWindow
from nebp_lightning.data.labels import DEVKIT_GATE, SceneLabels
from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.devkit import evaluate_tracking
from nebp_lightning.eval.output_policy import OutputPolicy
from nebp_lightning.eval.submission import TrackingSubmission
from nebp_lightning.hparams import METRIC_KEYS as METRICS
from nebp_lightning.hparams import log_run
from nebp_lightning.lit.diagnostics import CoefficientDiagnostics
from nebp_lightning.lit.enhancer import EnhancerFactory, check_patch_size, frame_hooks, make_bev_source
from nebp_lightning.lit.objective import LOSS_DEFAULTS, clutter_frame_loss, frame_losses, total_loss
from nebp_lightning.lit.plots import SceneTrace
from nebp_lightning.logs import to_run_log
from nebp_lightning.nn.base import EnhancementNetworks
from nebp_lightning.nn.encoder import BevInputs
from nebp_lightning.tracking import build_class_params, make_tracker

log = logging.getLogger(__name__)


class NebpPlusModule(LightningModule):
    """NEBP+ (paper Sec. III): networks, tracker and losses.

    networks: the factory of the networks (`model.networks`, a `_partial_: true` config of `NebpPlusNetworks` or
    `NebpNetworks` and their components), called with the data's BEV inputs and the loss weight u; or that
    config itself (a checkpoint's, which records it so that eval.py rebuilds the same networks). tracker: the
    tracker config (`params` defaults, `classes` overrides, `scale`, motion_model, `output_policy`). class_params:
    per-class values estimated from the training split (they sit between defaults and overrides). loss: `u` (the
    weight of L_F2), `affinity_weight`, `false_alarm_weight`, and for NEBP's correction of beta_i(0)
    `association_weight`, `missed_weight` (L_R, `nn/losses.py:association_loss`). optimizer / scheduler: factories
    (Hydra `_partial_` configs). bev_available: False for a data set without BEV maps. fast_eval: validate
    with the fast devkit-exact evaluator (config eval.fast) instead of the devkit's TrackingEval.
    input_stage: the per-class input-stage settings the detections were filtered with (kept in the
    checkpoint, so that `eval.py ckpt_path=...` filters the same way).
    shape_channels, heat_channels, heat_layout: the widths and heat layout of the BEV maps the networks read
    (`BevSource`; the encoder's input widths); the defaults are the synthetic world's, which every checkpoint
    written before these were recorded was trained on.
    """

    def __init__(self, networks: Callable[..., EnhancementNetworks] | Mapping[str, Any], tracker: Mapping[str, Any],
                 loss: Mapping[str, float] | None = None, class_params: Mapping[str, Mapping] | None = None,
                 optimizer: Callable | None = None, scheduler: Callable | None = None, bev_available: bool = True,
                 init_bias: Mapping[str, float] | None = None, seed: int = 0, fast_eval: bool = False,
                 input_stage: Mapping[str, Mapping] | None = None, shape_channels: int = 64, heat_channels: int = 32,
                 heat_layout: Sequence[str] | None = DEFAULT_HEAT_LAYOUT) -> None:
        super().__init__()
        heat_layout = None if heat_layout is None else [str(name) for name in heat_layout]  # a list in the hparams
        shape_channels, heat_channels = int(shape_channels), int(heat_channels)
        if heat_layout is not None and len(heat_layout) != heat_channels:
            raise ConfigError(f"model: heat_layout has {len(heat_layout)} entries, heat_channels={heat_channels}")
        factory = build(networks) if isinstance(networks, Mapping) else networks
        self.save_hyperparameters(ignore=["networks", "optimizer", "scheduler"])
        self.save_hyperparameters({"networks": config_of(factory)})
        self.optimizer_factory, self.scheduler_factory = optimizer, scheduler
        self.loss_cfg = {**LOSS_DEFAULTS, **dict(loss or {})}
        if not int(self.loss_cfg["clutter_reference_points"]) >= 1:
            raise ConfigError(f"model.loss.clutter_reference_points must be a positive count, got "
                              f"{self.loss_cfg['clutter_reference_points']!r}")
        if not 0.0 <= float(self.loss_cfg["u"]) <= 1.0:
            raise ConfigError(f"model.loss.u must lie in [0, 1] (paper Sec. III-D), got {self.loss_cfg['u']!r}")
        bev = BevInputs(bool(bev_available), shape_channels, heat_channels,
                        None if heat_layout is None else tuple(heat_layout))
        self.networks = factory(bev=bev, u=float(self.loss_cfg["u"]))
        init_bias = {"affinity": -3.0, "false_alarm": 3.0, **dict(init_bias or {})}
        self.networks.init_near_bp(init_bias["affinity"], init_bias["false_alarm"])
        self.tracker_cfg = dict(tracker)
        self.class_params: dict[str, ClassParams] = build_class_params(
            self.tracker_cfg["params"], self.tracker_cfg.get("classes"), class_params,
            scale=self.tracker_cfg.get("scale"))
        self.output_policy = OutputPolicy.from_config(self.tracker_cfg.get("output_policy"))
        self.tracker = self.make_tracker()
        self.bev: BevSource = NoBev()
        self._patch_cache: PatchCache | None = None
        self.label_gate = DEVKIT_GATE  # the datamodule's data.label_gate once set up
        self.output_dir: Path | None = None
        self.final_validation = False
        self.run_hparams: dict | None = None
        self._reset_scene(None)
        self._val_boxes: list = []
        self._val_trace: SceneTrace | None = None

    # --- tracker and labels -------------------------------------------------------------------------
    def make_tracker(self) -> MultiClassTracker:
        """A fresh tracker of this module's config, on the module's device."""
        return make_tracker(self.tracker_cfg, self.class_params, seed=int(self.hparams.seed)).to(self.device)

    def _apply(self, fn, *args, **kwargs):
        """`to` / `cuda` / `cpu` (Lightning moves the module with them): the tracker's state, which is no
        module buffer, follows the module's device."""
        module = super()._apply(fn, *args, **kwargs)
        if getattr(self, "tracker", None) is not None:
            self.tracker.to(self.device)
        return module

    def _reset_scene(self, scene_token: str | None) -> None:
        self._scene = scene_token
        self._prev_token: str | None = None
        self._labels = SceneLabels(self.class_params, self.label_gate)  # PO identities (bp-mot.md, labels)
        self.tracker.reset()

    def setup(self, stage: str) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is not None:
            datamodule.setup(stage)
            self.bev = make_bev_source(datamodule.bev, datamodule.dataroot)
            check_patch_size(self.networks, self.bev, datamodule.bev)
            self.label_gate = getattr(datamodule, "label_gate", DEVKIT_GATE)
            self._labels = SceneLabels(self.class_params, self.label_gate)

    @property
    def patch_cache(self) -> PatchCache:
        """The measurements' BEV patches of every sample seen, kept across epochs (of the current `bev`)."""
        if self._patch_cache is None or self._patch_cache.source is not self.bev:
            self._patch_cache = PatchCache(self.bev)
        return self._patch_cache

    # --- training -----------------------------------------------------------------------------------
    def _losses(self, record, po_instance: torch.Tensor) -> dict[str, torch.Tensor]:
        """The loss terms of one class and frame (`objective.frame_losses`)."""
        return frame_losses(self.networks, record, po_instance, self.loss_cfg,
                            self.class_params[record.class_name].num_iterations)

    def _clutter_loss(self, record, frame) -> torch.Tensor | None:
        """L_C of one class and frame (`objective.clutter_frame_loss`), None without false alarms."""
        return clutter_frame_loss(self.networks.clutter, record, frame,
                                  int(self.loss_cfg["clutter_reference_points"]),
                                  float(self.tracker.trackers[record.class_name].table.roi[0]))

    def unroll(self, window: SceneWindow) -> dict[str, torch.Tensor]:
        """Track the window's frames with the networks in the loop; the mean loss terms over (class, frame)."""
        if window.is_first or window.scene_token != self._scene:
            self._reset_scene(window.scene_token)
        else:
            self.tracker.detach()
        sums: dict[str, list[torch.Tensor]] = {}
        for frame in window.frames:
            enhancer = frame_hooks(self.networks, self.bev, frame, self._prev_token, record=True,
                                   patch_cache=self.patch_cache)
            tracks = self.tracker.step(frame.detections, frame.timestamp, frame.ego_xy,
                                       enhancer.hooks(self.class_params))
            for record in enhancer.records:
                po_instance = self._labels.po_instance(record.class_name, record.context.legacy.ids.tolist(),
                                                       record.context.legacy.ids.device)
                for key, value in self._losses(record, po_instance).items():
                    sums.setdefault(key, []).append(value)
                if getattr(self.networks, "clutter", None) is not None:
                    value = self._clutter_loss(record, frame)
                    if value is not None:
                        sums.setdefault("L_C", []).append(value)
            self._labels.update(frame, tracks)
            self._prev_token = frame.sample_token
        means = {key: torch.stack(values).mean() for key, values in sums.items()}
        means["loss"] = total_loss(means, self.loss_cfg, self.parameters())
        return means

    def training_step(self, window: SceneWindow, batch_idx: int) -> torch.Tensor:
        terms = self.unroll(window)
        for key, value in terms.items():
            self.log(f"train/{key}", value.detach().float(), on_step=True, on_epoch=True, batch_size=1,
                     prog_bar=key == "loss")
        for name, weight in self.networks.fusion_weights().items():
            self.log(f"fusion_weight/{name}", float(weight), on_step=False, on_epoch=True, batch_size=1)
        return terms["loss"]

    def configure_optimizers(self):
        groups = self.parameter_groups()
        if self.optimizer_factory is None:
            optimizer = torch.optim.Adam(groups, lr=1e-3)
        else:
            optimizer = self.optimizer_factory(params=groups)
        if self.scheduler_factory is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": self.scheduler_factory(optimizer=optimizer)}}

    def parameter_groups(self) -> list[dict]:
        """The optimizer's parameter groups: the clutter network's parameters (nn/clutter.py) train at its own
        rate (model.networks.clutter.lr), everything else at model.optimizer.lr."""
        clutter = getattr(self.networks, "clutter", None)
        if clutter is None:
            return [{"params": list(self.parameters())}]
        own = {id(p) for p in clutter.parameters()}
        groups = [{"params": [p for p in self.parameters() if id(p) not in own]},
                  {"params": list(clutter.parameters()), "lr": clutter.lr}]
        return [group for group in groups if group["params"]]

    # --- checkpoints --------------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Every random stream a training epoch draws from (the training tracker's, the process's), so that a
        run resumed from this checkpoint continues exactly as the uninterrupted run (the window order is a
        function of (seed, epoch), the weights and the optimizer are Lightning's)."""
        kind, key, pos, has_gauss, gauss = np.random.get_state()
        checkpoint["rng_states"] = {"tracker": self.tracker.rng_state(), "torch": torch.get_rng_state(),
                                    "numpy": [kind, key.tolist(), pos, has_gauss, gauss],  # torch.load-safe
                                    "python": random.getstate()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        states = checkpoint.get("rng_states")
        if states is None or self._trainer is None or self.trainer.state.fn != TrainerFn.FITTING:
            return  # only a resumed fit takes the streams over (evaluation builds fresh trackers)
        self.tracker.set_rng_state(states["tracker"])
        torch.set_rng_state(states["torch"])
        kind, key, pos, has_gauss, gauss = states["numpy"]
        np.random.set_state((kind, np.array(key, dtype=np.uint32), pos, has_gauss, gauss))
        random.setstate(states["python"])

    # --- validation ---------------------------------------------------------------------------------
    def enhancer_factory(self, tracker: MultiClassTracker, record: bool = False,
                         cache_patches: bool = False) -> EnhancerFactory:
        """The per-frame hooks of `tracker`; cache_patches: through the module's patch cache (validation, which
        sees the same samples every epoch; a single pass such as eval.py would only fill it)."""
        return EnhancerFactory(self.networks, self.bev, tracker, self.patch_cache if cache_patches else None,
                               record=record)

    def on_train_epoch_end(self) -> None:
        """The epoch's line in the run's log (the console has the progress bar's): its losses and validation."""
        if self.global_rank == 0:
            logged = self.trainer.callback_metrics
            metrics = {key: float(value) for key, value in sorted(logged.items())
                       if key.startswith(("train/", "val/")) and not key.endswith("_step") and value.numel() == 1
                       and not (key.endswith("_epoch") and key.removesuffix("_epoch") in logged)}
            to_run_log(f"epoch {self.current_epoch}: step {self.global_step}, "
                       + ", ".join(f"{key}={value:.4g}" for key, value in metrics.items()))

    def on_validation_epoch_start(self) -> None:
        self._val_boxes, self._val_trace, self._val_scenes = [], None, []
        self._val_tracker = self.make_tracker()
        self._val_diagnostics = CoefficientDiagnostics()

    def validation_step(self, window: SceneWindow, batch_idx: int) -> None:
        tracker = self._val_tracker
        self._val_scenes.append(window.scene_token)
        labelled = all(d.gt_instance is not None for frame in window.frames for d in frame.detections.values())
        factory = self.enhancer_factory(tracker, record=labelled, cache_patches=True)
        labels = SceneLabels(tracker.trackers, self.label_gate) if labelled else None
        tracker.reset()
        trace = SceneTrace() if self._val_trace is None and self.global_rank == 0 else None
        for frame in window.frames:
            with torch.no_grad():
                out = tracker.step(frame.detections, frame.timestamp, frame.ego_xy, factory(frame))
                if labels is not None:
                    for record in factory.last.records:
                        po_instance = labels.po_instance(record.class_name, record.context.legacy.ids.tolist(),
                                                         record.context.legacy.ids.device)
                        self._val_diagnostics.add(record, po_instance, self._losses(record, po_instance),
                                                  self.networks.use_affinity)
                    labels.update(frame, out)
            for name, tracks in out.items():
                self._val_boxes.extend(self.output_policy.submit(tracks, name, frame.sample_token,
                                                                 id_prefix=f"{window.scene_token[:8]}-"))
            if trace is not None:
                trace.add(frame, out)
        if trace is not None:
            self._val_trace = trace
            self._val_trace_scene = window.scene_token

    def _gathered(self, items: list) -> list:
        """`items` of every rank (DDP), in rank order."""
        if self.trainer.world_size <= 1 or not torch.distributed.is_initialized():
            return items
        gathered = [None] * self.trainer.world_size
        torch.distributed.all_gather_object(gathered, items)
        return [item for part in gathered for item in part]

    def _warn_untracked_scenes(self, source, tracked: list[str]) -> None:
        """Say loudly when validation tracked part of the split (trainer.limit_val_batches, debug=limit): the
        evaluation counts the objects of the other scenes as missed, so val/amota is not the split's."""
        count, total = len(set(tracked)), len(source.scene_tokens)
        if count < total:
            log.warning("validation tracked %d of the %d scenes of split %r (trainer.limit_val_batches=%s): the "
                        "objects of the other %d count as missed, so val/* is not the metric of the split",
                        count, total, source.split, self.trainer.limit_val_batches, total - count)

    def _validation_dir(self) -> Path:
        root = self.output_dir or Path(self.trainer.default_root_dir)
        return root if self.final_validation else root / "val" / f"epoch_{self.current_epoch:03d}"

    def on_validation_epoch_end(self) -> None:
        boxes, scenes = self._gathered(self._val_boxes), self._gathered(self._val_scenes)
        metrics = None
        if self.global_rank == 0:
            source = self.trainer.datamodule.val_source
            self._warn_untracked_scenes(source, scenes)
            submission = TrackingSubmission(source.sample_tokens())
            submission.add(boxes)
            out_dir = self._validation_dir()
            result = submission.write(out_dir / "tracking_results.json")
            metrics = evaluate_tracking(result, source.dataroot, source.version, source.split, out_dir,
                                        fast=bool(self.hparams.get("fast_eval", False)),
                                        nusc=getattr(source, "nusc", None))
            self._log_figure()
        if self.trainer.world_size > 1:
            metrics = self.trainer.strategy.broadcast(metrics, src=0)
        self.last_val_metrics = metrics
        for key in METRICS:
            self.log(f"val/{key}", float(metrics[key]), batch_size=1, prog_bar=key == "amota")
        if self.final_validation and self.global_rank == 0 and self.run_hparams is not None:
            # The HPARAMS tab: the run's configuration with its final metrics (logged while the logger is open).
            log_run(self.loggers, self.run_hparams, {f"hp/{k}": float(metrics[k]) for k in METRICS}, self.global_step)
        for name, values in metrics.get("per_class", {}).items():
            for key in ("amota", "amotp", "ids", "recall"):
                value = float(values[key])
                if math.isfinite(value):
                    self.log(f"val_{key}/{name}", value, batch_size=1)
        for key, value in self._val_diagnostics.gathered(self.trainer.world_size).summary().items():
            if math.isfinite(value):
                self.log(f"val/{key}", value, batch_size=1)

    def _log_figure(self) -> None:
        experiment = getattr(self.logger, "experiment", None)
        if self._val_trace is None or not hasattr(experiment, "add_figure"):
            return
        figure = self._val_trace.figure(f"scene {self._val_trace_scene[:8]}, epoch {self.current_epoch}")
        experiment.add_figure("val/bev_tracks", figure, global_step=self.global_step)
