defaults:
  - _self_
  - data: synthetic
  - input_stage: default   # score threshold, NMS and cap between the detection file and BP
  - tracker: gaussian   # closed-form BP messages; tracker=particle is the paper's particle implementation
  - model: nebp_plus
  - trainer: cpu
  - logger: tensorboard
  - callbacks: default
  - paths: default
  - hydra: train       # hydra/default, and a resumed run continues in its own directory
  - experiment: null
  - hparams_search: null
  - optional local: default   # user_conf/local/default.yaml of the working directory: this machine's settings
  - debug: null

task_name: train
tags: []
seed: 0
ckpt_path: null          # resume training from this checkpoint
torch_threads: 1         # torch intra-op threads; small tensor programs run fastest single-threaded
final_validation: true   # validate the best checkpoint after fit, writing OUT/tracking_results.json
progress: true
eval:
  fast: true             # validation during training with the fast devkit-exact evaluator (eval/fast.py)
hydra:
  searchpath:
    - file://user_conf   # user configs: user_conf/ of the working directory (user_conf/data/mine.yaml, ...)
  job:
    name: train   # the log file OUT/train.log (the task function lives in nebp_lightning.commands)
