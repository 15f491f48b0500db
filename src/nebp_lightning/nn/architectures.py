"""The network classes by the name `model.architecture` gives them, and `build_networks`.

Its own module (not nn/base.py) so that nn/base.py, which both architectures import, imports neither of them.
"""

from __future__ import annotations

import inspect
from typing import Any, Mapping

from nebp_lightning.errors import ConfigError
from nebp_lightning.nn.base import EnhancementNetworks
from nebp_lightning.nn.nebp import NebpNetworks
from nebp_lightning.nn.nebp_plus import NebpPlusNetworks

ARCHITECTURES: dict[str, type[EnhancementNetworks]] = {"nebp_plus": NebpPlusNetworks, "nebp": NebpNetworks}


def architecture_settings(architecture: str) -> set[str]:
    """The keys of `model.networks` the architecture takes (its class's constructor arguments)."""
    if architecture not in ARCHITECTURES:
        raise ConfigError(f"model.architecture={architecture!r} is not an architecture; known: {sorted(ARCHITECTURES)}")
    return set(inspect.signature(ARCHITECTURES[architecture].__init__).parameters) - {"self"}


def build_networks(architecture: str, networks: Mapping[str, Any], bev_available: bool = True,
                   optional: Mapping[str, Any] | None = None) -> EnhancementNetworks:
    """The networks of `model.architecture` ('nebp_plus' or 'nebp') from the keys of `model.networks`.

    A key the architecture does not take is a ConfigError naming it (and the architecture that takes it, if
    any); `optional` holds values the caller derives (e.g. the loss weight u), passed only where taken.
    """
    accepted = architecture_settings(architecture)
    unknown = sorted(set(networks) - accepted)
    if unknown:
        owners = [name for name in ARCHITECTURES if name != architecture and unknown[0] in architecture_settings(name)]
        where = f" (a setting of model.architecture={owners[0]})" if owners else ""
        raise ConfigError(f"model.networks.{unknown[0]} is not a setting of model.architecture={architecture!r}{where}; "
                          f"it takes {sorted(accepted)}")
    kwargs = {**{k: v for k, v in dict(optional or {}).items() if k in accepted}, **dict(networks)}
    return ARCHITECTURES[architecture](bev_available=bev_available, **kwargs)
