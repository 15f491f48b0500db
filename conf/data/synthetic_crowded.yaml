# A harder embedded world for the association (the affinity network's study, docs/results.md, "A crowded
# world"): three times the objects per scene, about three times the detector's position noise and twice its
# outliers. On the default world BP's own association is right for almost every true pair and the f_rho
# oracle gains nothing; here it gains on the held-out split.
#   python eval.py experiment=oracle_affinity data=synthetic_crowded data.split=synth_test
defaults:
  - synthetic
  - _self_

synthetic:
  objects_per_scene: 96
  pos_noise_std_near: 0.35
  pos_noise_std_per_m: 0.01
  outlier_prob: 0.15
