# Cosine annealing of the learning rate over the run: `model/scheduler=cosine`.
_target_: torch.optim.lr_scheduler.CosineAnnealingLR
_partial_: true
T_max: ${trainer.max_epochs}
eta_min: 1.0e-5
