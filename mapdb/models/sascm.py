"""SASCM neighbourhood-consensus head: three 4D conv + ReLU layers on a 4D score tensor (eq. 5).

NCNet-style (Rocco et al.): a correct match has supporting matches in its 4D neighbourhood, so
convolving the SoftMNN-filtered similarity tensor learns to keep those and drop isolated ones.
The math (4D conv, symmetric application, SoftMNN) lives in `mapdb.coarse`; this file only holds
the parameters. A trained head ships (`mapdb/weights/sascm_head.pt`, made by `mapdb train sascm`,
model card beside it), but the default pipeline stays training-free unless a head is passed.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Optional, Sequence, Union

import torch
from torch import nn

from mapdb import weights as weights_registry
from mapdb.coarse import conv4d
from mapdb.errors import InputError, WeightsError

logger = logging.getLogger(__name__)

default_conf = {
    "channels": (16, 16, 1),  # output channels of each 4D conv layer; the last must be 1
    "kernel": 3,  # odd 4D kernel side (one value for every layer)
}


class Conv4d(nn.Module):
    """One 'same'-padded 4D convolution, weight (Cout, Cin, k, k, k, k)."""

    def __init__(self, cin: int, cout: int, kernel: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(cout, cin, *(kernel,) * 4))
        self.bias = nn.Parameter(torch.empty(cout))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Same scheme as nn.Conv3d (kaiming-uniform weights, uniform bias by fan-in).
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        bound = 1.0 / math.sqrt(self.weight[0].numel())
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return conv4d(x, self.weight, self.bias)


class NeighbourhoodConsensus(nn.Module):
    default_conf = default_conf

    def __init__(self, channels: Sequence[int] = default_conf["channels"],
                 kernel: int = default_conf["kernel"]) -> None:
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if not channels or channels[-1] != 1 or kernel % 2 == 0:
            raise InputError(f"NeighbourhoodConsensus needs channels ending in 1 and an odd "
                             f"kernel, got channels={channels} kernel={kernel}")
        self.conf = {"channels": channels, "kernel": int(kernel)}
        cins = (1,) + channels[:-1]
        self.layers = nn.ModuleList(Conv4d(ci, co, kernel) for ci, co in zip(cins, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, 1, ha, wa, hb, wb) score tensor -> (B, 1, ha, wa, hb, wb), >= 0."""
        for layer in self.layers:
            x = torch.relu(layer(x))
        return x


def load(weights: Optional[Union[str, Path]] = None, pretrained: bool = True,
         device: Union[str, torch.device] = "cpu", **conf) -> NeighbourhoodConsensus:
    """A head in eval mode: trained weights from `weights` (or $MAPDB_WEIGHTS/sascm_head.pt), or
    random init with pretrained=False. The file holds a state dict, or {"conf", "state_dict"}."""
    conf = {**default_conf, **conf}
    state = None
    if weights is not None and str(weights) == "sascm_head" and not Path(weights).is_file():
        weights = None  # the registry's name for the shipped head (`--conf '{"head": ...}'`)
    if pretrained:
        # the shipped file is sha256-checked; a user's own head (any conf) is not
        path = weights_registry.find("sascm_head", Path(weights) if weights else None,
                                     check=weights is None)
        obj = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(obj, dict) and "state_dict" in obj:
            conf = {**conf, **obj.get("conf", {})}
            obj = obj["state_dict"]
        state = obj
    model = NeighbourhoodConsensus(**conf)
    if state is not None:
        try:
            model.load_state_dict(state, strict=True)
        except (RuntimeError, TypeError, AttributeError) as exc:
            raise WeightsError(f"{path}: not a SASCM head for conf {model.conf} "
                               f"({str(exc).splitlines()[0]}); pass the matching --head file "
                               f"or train a new one for this conf") from None
        logger.info("sascm head from %s", path)
    return model.to(device).eval()
