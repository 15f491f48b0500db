# @package _global_
# The paper's recipe (Table II on the paper's tracker): NEBP+ with the paper's inputs only (every switch "not in
# the paper" off, as in experiment=nebp_plus), on particle BP with 10^4 particles, POs reported when declared
# (r > T_dec), labels and the pairs of L_A as NEBP's, the raw motion difference L_m; the open choices as the
# authors' NEBP code (docs/architecture.md, "The paper's recipe").
defaults:
  - nebp_plus
  - override /tracker: particle

task_name: paper
tags: [nebp_plus, paper]
tracker:
  params:
    num_particles: 10000          # Sec. IV-A
    rejuvenation_ess: 0.0         # the plain bootstrap particle filter (no redraw of degenerate clouds)
  output_policy:
    submit_threshold: 0.5         # Sec. II-C: a PO is declared, and reported, when r > T_dec = 0.5
data:
  label_gate: reference           # NEBP's labels: clip(max(w, l), 0.6, 2.0) m
  window_length: 1                # the authors step the optimizer frame by frame
model:
  networks:
    affinity:
      motion_scale: [1.0, 1.0, 1.0, 1.0]  # L_m = M^i - M^j as eq. (L_m) writes it
      pairs: all                  # L_A over every PO-measurement pair of a class (eqs. L_A1, L_A2; NEBP's pairs)
