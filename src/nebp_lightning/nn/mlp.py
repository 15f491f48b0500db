"""The multilayer perceptron every NEBP+ network is built from (paper Sec. IV-A)."""

from __future__ import annotations

from typing import Sequence

from torch import nn

from nebp_lightning.errors import ConfigError


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, negative_slope: float = 0.01) -> nn.Sequential:
    """Linear layers with leaky ReLU activations in the hidden layers and a linear output layer.

    The paper's D_m, D_b, D_s, D_h, D_w, D_Aff and D_Far are all of this form; output nonlinearities
    (the sigmoids of omega and f_omega) are applied by the networks that own them.
    """
    sizes = [in_dim, *hidden, out_dim]
    if any(int(s) != s or s < 1 for s in sizes):
        raise ConfigError(f"mlp layer sizes must be positive integers, got in={in_dim}, hidden={list(hidden)}, "
                          f"out={out_dim}")
    layers: list[nn.Module] = []
    for d_in, d_out in zip(sizes[:-2], sizes[1:-1]):
        layers += [nn.Linear(int(d_in), int(d_out)), nn.LeakyReLU(negative_slope)]
    layers.append(nn.Linear(int(sizes[-2]), int(sizes[-1])))
    return nn.Sequential(*layers)
