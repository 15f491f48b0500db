"""The Hydra configs of nebp-train / nebp-eval (train.py, eval.py); an install ships this folder as the package
`nebp_lightning.conf` (pyproject.toml's package-dir), and `nebp_lightning.configs.config_dir` finds it."""
