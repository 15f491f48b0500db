# Step decay of the learning rate: `model/scheduler=step`.
_target_: torch.optim.lr_scheduler.StepLR
_partial_: true
step_size: 2
gamma: 0.3
