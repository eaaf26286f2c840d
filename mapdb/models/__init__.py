"""Model registry by file name: `mapdb/models/<name>.py` defines the network `<name>`.

`load_model(name, **kwargs)` imports `mapdb.models.<name>` and calls its module-level
`load(**kwargs)`, which returns an `nn.Module` in eval mode (random init with `pretrained=False`).
A new model is a new file with a `load` function plus a preset in `mapdb/extract.py`.
"""

from __future__ import annotations

import importlib

from mapdb.errors import InputError, WeightsError


def load_model(name: str, **kwargs):
    try:
        module = importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"{__name__}.{name}":
            raise InputError(f"unknown model {name!r}: no file mapdb/models/{name}.py") from None
        raise
    return module.load(**kwargs)


def read_state(path) -> dict:
    """A torch state dict from `path` (weights_only); WeightsError naming the file otherwise."""
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling errors come in many types
        raise WeightsError(f"{path}: not a readable torch weights file ({exc}); "
                           "reinstall it or pass the right --weights") from None
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: expected a state dict, got {type(state).__name__}")
    return state
