"""Where the Hydra configs of nebp-train / nebp-eval (train.py, eval.py) are.

The repository keeps them in its top-level `conf/`; a wheel ships that folder as the package `nebp_lightning.conf`
(pyproject.toml's package-dir mapping). So an installed package finds them in its own directory, and a package
imported from a checkout (`PYTHONPATH=src`, an editable install, whose `src/nebp_lightning/` has no `conf/`)
finds them at the top of that checkout. User configs are elsewhere: `user_conf/` of the working directory
(`hydra.searchpath` in train.yaml and eval.yaml).
"""

from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


def config_dir(package_dir: Path = PACKAGE_DIR) -> Path:
    """The folder holding train.yaml and eval.yaml: `<package>/conf` when installed, else the checkout's `conf/`
    (`<package>/../../conf`: src/nebp_lightning -> the repository)."""
    for candidate in (package_dir / "conf", package_dir.parent.parent / "conf"):
        if (candidate / "train.yaml").is_file():
            return candidate
    raise FileNotFoundError(f"no Hydra configs (train.yaml) in {package_dir / 'conf'} or "
                            f"{package_dir.parent.parent / 'conf'}: a broken install of nebp-lightning")
