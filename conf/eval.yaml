defaults:
  - _self_
  - data: synthetic
  - tracker: particle
  - paths: default
  - hydra: default
  - experiment: null

task_name: eval
seed: 0
ckpt_path: null      # a trained NEBP+ checkpoint (experiment=nebp_plus)
progress: true
torch_threads: 1   # torch intra-op threads; small tensor programs run fastest single-threaded
verbose_devkit: false
score_decimals: null # round scores before the devkit's threshold sweep (faster; may change metrics slightly)
