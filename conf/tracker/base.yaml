# What every BP backend shares (gaussian.yaml and particle.yaml extend it; not a tracker on its own).
# `params` holds ClassParams defaults for every class; `classes.<name>` overrides them per class; parameters
# estimated from data.train_split sit in between. A parameter that only one backend reads is null here and
# set by that backend's file; a value for it with another backend is an error naming that backend.
defaults:
  - output_policy: default   # which POs are submitted, with which tracking score
  - _self_

backend: ???                          # gaussian | particle: select tracker=gaussian or tracker=particle
motion_model: constant_acceleration   # or constant_velocity
params_file: null                     # a parameter file (YAML/JSON): OUT/class_params.yaml (estimator), SWEEP/best_params.yaml (sweep)
estimate: true                        # estimate per-class parameters from data.train_split when it is given
estimate_outliers: false              # not in the paper: also estimate outlier_prob / outlier_scale (data/estimate.py)
params:
  survival_prob: 0.999
  detection_prob: 0.9
  clutter_mean: 5.0
  birth_mean: 0.01
  meas_std_pos: 0.5
  meas_std_vel: 1.0
  outlier_prob: 0.0                   # not in the paper: w of the scale-mixture noise for displaced boxes (0: Gaussian)
  outlier_scale: 3.0                  # its outlier component's position std, in units of meas_std_pos
  driving_noise_std: 2.0
  birth_vel_std: 5.0
  birth_acc_std: 1.0
  clutter_vel_max: 20.0
  num_iterations: 20
  tolerance: 1.0e-7
  prune_threshold: 1.0e-4
  declare_threshold: 0.5
  gate_sigma: 5.0
  roi_half_width: ${data.roi_half_width}
  num_particles: null                 # particle backend only (particle.yaml)
  rejuvenation_ess: null              # particle backend only (particle.yaml)
  lazy_births: null                   # particle backend only (particle.yaml)
classes: {}
scale:                                # field -> factor on every class's value (after estimates and `classes`);
                                      # for survival_prob and detection_prob the factor scales 1 - p; null: 1
  survival_prob: null
  detection_prob: null
  clutter_mean: null
  birth_mean: null
  meas_std_pos: null
  meas_std_vel: null
  outlier_prob: null
  outlier_scale: null
  driving_noise_std: null
  birth_vel_std: null
  birth_acc_std: null
  clutter_vel_max: null
  num_iterations: null
  tolerance: null
  prune_threshold: null
  declare_threshold: null
  gate_sigma: null
  roi_half_width: null
  num_particles: null                 # particle backend only
  rejuvenation_ess: null              # particle backend only
