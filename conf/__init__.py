"""The Hydra configs of nebp-train / nebp-eval (train.py, eval.py): `pkg://nebp_lightning.conf`."""
