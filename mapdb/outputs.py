"""Output paths, checked before any work starts, and write failures as clean errors.

Every command that writes files checks its outputs first: the folder exists and is writable,
the path is not a folder, an existing file is replaced only with --overwrite, and no output is
the same file as an input or as another output (a typo that would destroy a GeoTIFF or a
flight log). Write failures become one line naming the file, and a full disk says so.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Iterable, Mapping, Optional, Type

from mapdb.errors import InputError, MapdbError, NoSpaceError, PackError


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def check_outputs(outputs: Mapping[str, Optional[Path]], inputs: Iterable[Path] = (), *,
                  overwrite: bool = False, keep: Iterable[str] = (),
                  error: Type[MapdbError] = InputError,
                  exists_error: Optional[Type[MapdbError]] = None) -> None:
    """Refuse, with one line naming the option and the path, an output that cannot be written
    or would destroy something. `outputs` maps an option name (e.g. '-o', '--geojson') to its
    path (None = not asked for); `keep` names outputs allowed to exist (e.g. resumed ones)."""
    given = {k: Path(v) for k, v in outputs.items() if v is not None}
    inputs = [Path(p) for p in inputs]
    keep = set(keep)
    seen: list[tuple[str, Path]] = []
    for opt, path in given.items():
        parent = path.parent if str(path.parent) else Path(".")
        if path.is_dir():
            raise error(f"{opt} {path}: is a folder; give a file path")
        if not parent.is_dir():
            raise error(f"{opt} {path}: folder {parent} does not exist; create it or choose "
                        "another path")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise error(f"{opt} {path}: folder {parent} is not writable; choose another path")
        for src in inputs:
            if _same(path, src):
                raise error(f"{opt} {path} is an input of this command; choose another output "
                            "path (it would be overwritten)")
        for other, p in seen:
            if _same(path, p):
                raise error(f"{opt} and {other} are the same file {path}; give each output its "
                            "own path")
        seen.append((opt, path))
        if path.exists() and not overwrite and opt not in keep:
            raise (exists_error or error)(f"{path} exists; pass --overwrite to replace it")


def is_enospc(exc: BaseException) -> bool:
    # h5py often reports the C library's errno only inside its message.
    text = str(exc)
    return (getattr(exc, "errno", None) == errno.ENOSPC or "No space left" in text
            or "errno = 28," in text)


def write_error(exc: OSError, path: Path, error: Type[MapdbError] = PackError) -> MapdbError:
    """A failed write as one clean error (NoSpaceError when the disk is full)."""
    if isinstance(exc, MapdbError):
        return exc
    if is_enospc(exc):
        return NoSpaceError(f"no space left on device writing {path}; free space and run the "
                            "same command again to resume")
    return error(f"cannot write {path}: {exc}; check the disk and run the same command again")
