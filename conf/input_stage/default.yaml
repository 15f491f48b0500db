# The input stage between the detection file and BP (data/input_stage.py): per class a score threshold,
# centre-distance NMS within the class and across classes, and a cap on boxes per sample. The settings are
# estimated from data.train_split (saved in OUT/class_params.yaml under input_stage) or read from
# tracker.params_file; a non-null value here overrides them for every class, classes.<name>.<field> for one.
enabled: true
estimate: true             # estimate the settings from data.train_split when it is given
true_detection_cost: 50.0  # estimation: a removed true detection counts as this many removed false alarms
cross_class: true          # estimation: also estimate cross_nms_radius (else 0: no cross-class NMS)
score_threshold: null      # e.g. 0.1
nms_radius: null           # metres; 0 switches the NMS off
cross_nms_radius: null     # metres; 0 switches the cross-class NMS off
max_boxes: null            # boxes per class and sample
classes: {}                # e.g. classes.car.nms_radius=2.0
