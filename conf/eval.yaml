defaults:
  - _self_
  - data: synthetic
  - input_stage: default   # score threshold, NMS and cap between the detection file and BP
  - tracker: gaussian   # closed-form BP messages; tracker=particle is the paper's particle implementation
  - model: null       # experiment=nebp_plus sets it; eval.py then needs ckpt_path
  - logger: tensorboard   # metrics and HPARAMS under OUT/tensorboard (logger=none: none)
  - paths: default
  - hydra: default
  - experiment: null
  - hparams_search: null   # bp_optuna: tune BP's parameters and output policy (eval.py -m ...)
  - optional local: default   # user_conf/local/default.yaml of the working directory: this machine's settings

task_name: eval
seed: 0
ckpt_path: null      # a trained NEBP+ checkpoint (experiment=nebp_plus)
oracle: null         # experiment=oracle: f_omega / f_rho from the ground truth instead of networks
progress: true
torch_threads: 1   # torch intra-op threads; small tensor programs run fastest single-threaded
verbose_devkit: false
eval:
  fast: false        # true: the fast devkit-exact evaluator (eval/fast.py) instead of the devkit's TrackingEval
  processes: 1       # > 1: the split's scenes tracked in that many forked CPU processes, evaluated once
  scene_batch: auto  # scenes stepping together as one BP program (throughput, the same tracks): auto = 32 for the
                     # Gaussian BP, 1 for the particle backend (its random stream) and with networks; or a number
  reuse_inputs: false  # true: runs in one process with the same data and input stage share the estimate and frames
  affinity: true     # false: an NEBP+ checkpoint tracks without its affinity term (f_rho = 0): what that term adds
  device: cpu        # cpu | cuda | cuda:N | auto (cuda when present, else cpu): the checkpoint is loaded onto it and
                     # the tracker and networks run on it (the same tracks; Gaussian backend up to rounding)
  evaluate: true     # false: write OUT/tracking_results.json and do not evaluate it; for a split without annotations
                     # (nuScenes test), whose submission goes to the evaluation server
  render_curves: false  # true: the devkit's per-class metric curves (vs recall) as OUT/plots/*.png, either evaluator
  meta:              # the submission's meta: the inputs the detections (and the BEV maps) were computed from
    use_camera: false
    use_lidar: true
    use_radar: false
    use_map: false
    use_external: false
hydra:
  searchpath:
    - file://user_conf   # user configs: user_conf/ of the working directory (user_conf/data/mine.yaml, ...)
  job:
    name: eval   # the log file OUT/eval.log (the task function lives in nebp_lightning.commands)
