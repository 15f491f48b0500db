"""The torch device a command runs on, from its config, checked against this machine before any data is read.

`eval.py` reads `eval.device` (`resolve_device`); `train.py` leaves the device to Lightning's trainer
(`trainer=gpu`) and only checks that the accelerator it asks for exists (`check_trainer_device`), so that a
missing GPU is one line naming the key instead of Lightning's traceback after the data set-up.
"""

from __future__ import annotations

import re
from typing import Any, Mapping

import torch

from nebp_lightning.errors import ConfigError

DEVICE_CHOICES = "cpu, cuda, cuda:N or auto (cuda when a CUDA device is present, else cpu)"
GPU_ACCELERATORS = ("gpu", "cuda")  # Lightning's names of a CUDA accelerator


def cuda_device_count() -> int:
    """The CUDA devices torch can use here (0 on a CPU-only machine or a CPU build of torch)."""
    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def available_devices() -> str:
    """What this machine offers, for error messages: 'cpu' or 'cpu, cuda:0, cuda:1'."""
    return ", ".join(["cpu", *(f"cuda:{index}" for index in range(cuda_device_count()))])


def resolve_device(value: Any, key: str = "eval.device") -> torch.device:
    """The device of a config value: cpu (also for null), cuda (= cuda:0), cuda:N, or auto (cuda:0 when a
    CUDA device is present, else cpu). A ConfigError naming `key` for another value or a device this
    machine does not have. CUDA devices always carry their index, so that device comparisons with a
    module's `.device` (cuda:0) hold."""
    text = "cpu" if value is None else str(value).strip().lower()
    if text == "auto":
        return torch.device("cuda:0" if cuda_device_count() else "cpu")
    match = re.fullmatch(r"cpu|cuda(?::(\d+))?", text)
    if match is None:
        raise ConfigError(f"{key}={value!r}: must be {DEVICE_CHOICES}")
    if text == "cpu":
        return torch.device("cpu")
    index, count = int(match.group(1) or 0), cuda_device_count()
    if index >= count:
        have = "no CUDA device" if count == 0 else f"{count} CUDA device{'s' if count > 1 else ''}"
        raise ConfigError(f"{key}={value}: this machine has {have} (available: {available_devices()}); "
                          f"use {key}=cpu or {key}=auto")
    return torch.device("cuda", index)


def check_trainer_device(trainer: Mapping[str, Any]) -> None:
    """train.py: a trainer config asking for a CUDA accelerator (trainer=gpu) on a machine without one, or
    for more CUDA devices than it has, is a ConfigError naming the key."""
    accelerator = str(trainer.get("accelerator", "cpu")).lower()
    if accelerator not in GPU_ACCELERATORS:
        return
    count = cuda_device_count()
    if count == 0:
        raise ConfigError(f"trainer.accelerator={accelerator}: this machine has no CUDA device (available: "
                          f"{available_devices()}); train on the CPU with trainer=cpu")
    devices = trainer.get("devices")
    if isinstance(devices, int) and not isinstance(devices, bool) and devices > count:
        raise ConfigError(f"trainer.devices={devices}: this machine has {count} CUDA device"
                          f"{'s' if count > 1 else ''} (available: {available_devices()})")
