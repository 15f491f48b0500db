# The particle-based BP tracker (paper Sec. II, III-A).
defaults:
  - base
  - _self_

backend: particle
params:
  num_particles: 1000                 # particles per PO (the paper: 10000)
  rejuvenation_ess: 0.1               # redraw POs whose ESS after an update is below 0.1 P from their moment-matched Gaussian (0: off)
  lazy_births: true                   # a new PO stays Gaussian (Kalman-predicted) until first gated, then draws its particles (exact in distribution; false: at birth)
