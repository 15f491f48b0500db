# No input stage: every box of the detection file reaches BP (what the paper's pipeline gets after its
# detector's own NMS).
enabled: false
estimate: false
true_detection_cost: 50.0
cross_class: true
score_threshold: null
nms_radius: null
cross_nms_radius: null
max_boxes: null
classes: {}
