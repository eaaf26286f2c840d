"""Model registry by file name: `mapdb/models/<name>.py` defines the network `<name>`.

`load_model(name, **kwargs)` imports `mapdb.models.<name>` and calls its module-level
`load(**kwargs)`, which returns an `nn.Module` in eval mode (random init with `pretrained=False`).
A new model is a new file with a `load` function plus a preset in `mapdb/extract.py`.
"""

from __future__ import annotations

import importlib

from mapdb.errors import InputError


def load_model(name: str, **kwargs):
    try:
        module = importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"{__name__}.{name}":
            raise InputError(f"unknown model {name!r}: no file mapdb/models/{name}.py") from None
        raise
    return module.load(**kwargs)
