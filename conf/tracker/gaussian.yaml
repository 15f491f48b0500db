# The Gaussian-belief BP tracker (bp/gaussian.py): closed-form messages for the linear-Gaussian models, one
# mean and covariance per PO (no particles: a value for tracker.params.num_particles is an error).
defaults:
  - base
  - _self_

backend: gaussian
