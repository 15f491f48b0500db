"""What `eval.py` (and the validation of `train.py`) do, as plain functions of a composed config: the names of
`nebp_lightning.tasks` in one place (`tasks.evaluate`: eval.py's task, `tasks.train`: train.py's,
`tasks.checkpoint_settings`: eval.py with ckpt_path, `tasks.tracker_params`: the BP parameters and their
files, `tasks.common`: what both share)."""

from nebp_lightning.tasks.checkpoint_settings import (REESTIMATE_KEYS, SELECTED_CHECKPOINT_FILE,  # noqa: F401
                                                      checkpoint_file, checkpoint_tracker, drop_affinity_term,
                                                      merged_tracker_cfg, override_keys, refuse_model_overrides,
                                                      trained_lr)
from nebp_lightning.tasks.common import (CONFIG_DIR, _instantiate_group, apply_threads, format_metrics,  # noqa: F401
                                         reused_inputs, to_plain, write_json)
from nebp_lightning.tasks.evaluate import (FAST_HINT, check_annotated, eval_device, eval_evaluate,  # noqa: F401
                                           eval_fast, eval_meta, eval_render_curves, open_split, run_eval,
                                           track_and_evaluate)
from nebp_lightning.tasks.tracker_params import (TUNING_KEY, configured_params, configured_tracker,  # noqa: F401
                                                 estimate_or_load_params, estimated_params, output_policy,
                                                 save_tracker_params, tracker_config, warn_if_tuned_on)
from nebp_lightning.tasks.train import (build_training, held_out_source, make_datamodule,  # noqa: F401
                                        report_held_out, run_train, train_callbacks, train_hparams)
