"""Output paths, checked before any work starts, and write failures as clean errors.

Every command that writes files checks its outputs first, with `check_outputs`: the folder exists
and can really be written (a probe file is created and removed, since `os.access` says yes to
root on an immutable folder), the path is not a folder (or, for a folder output, not a file), an
existing file is replaced only with --overwrite, and no output is the same file as an input or as
another output (a typo that would destroy a GeoTIFF, a flight log or one of its photos); symlinks
and hard links are seen through. Write failures become one line naming the file (`write_error`),
and a full disk says so; `reserve` finds a full disk before a write that must not fail halfway.
"""

from __future__ import annotations

import errno
import os
import re
import tempfile
from pathlib import Path
from typing import Iterable, Mapping, Optional, Type

from mapdb.errors import InputError, MapdbError, NoSpaceError, PackError


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def _stat_key(p: Path) -> Optional[tuple[int, int]]:
    try:
        st = os.stat(p)
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def _probe_folder(folder: Path) -> Optional[str]:
    """Why files cannot be created in `folder` (None: they can). A real try: permission bits,
    read-only mounts and immutable folders all answer differently to root and to users."""
    if not os.access(folder, os.W_OK | os.X_OK):  # the users' answer, without a trace
        return "permission denied"
    try:
        fd, name = tempfile.mkstemp(prefix=".mapdb-probe-", dir=folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(name)
    return None


def _probe_file(path: Path) -> Optional[str]:
    """Why the existing file `path` cannot be replaced or appended to (None: it can); opening
    it for appending changes neither its bytes nor its times."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    return None


def _existing_ancestor(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_outputs(outputs: Mapping[str, Optional[Path]], inputs: Iterable[Path] = (), *,
                  overwrite: bool = False, keep: Iterable[str] = (),
                  error: Type[MapdbError] = InputError,
                  exists_error: Optional[Type[MapdbError]] = None,
                  folders: Mapping[str, Iterable[str]] = {},  # noqa: B006 (read only)
                  replace: Iterable[str] = (), parents: Iterable[str] = ()) -> None:
    """Refuse, with one line naming the option and the path, an output that cannot be written
    or would destroy something.

    `outputs` maps an option name (e.g. '-o', '--geojson') to its path (None = not asked for).
    `keep` names outputs allowed to exist (e.g. resumed ones); `replace` names outputs a command
    always replaces (eval --json). `folders` names the folder outputs (created when missing,
    parents too) with the file names written in them, checked against the inputs and the other
    outputs like file outputs. `parents` names file outputs whose missing folders are made.
    `inputs` are files or folders that must survive.
    """
    given = {k: Path(v) for k, v in outputs.items() if v is not None}
    inputs = [Path(p) for p in inputs if p is not None]
    keep, replace, parents = set(keep), set(replace), set(parents)
    input_keys = {k for k in map(_stat_key, inputs) if k is not None}
    probed: dict[Path, Optional[str]] = {}
    files: list[tuple[str, Path]] = []  # every file written, for the clash checks
    for opt, path in given.items():
        if opt in folders:
            if path.exists() and not path.is_dir():
                raise error(f"{opt} {path}: is a file; give a folder path")
            base = path if path.is_dir() else _existing_ancestor(path)
            if not base.is_dir():
                raise error(f"{opt} {path}: {base} is a file, not a folder; choose another path")
            if _stat_key(path) in input_keys:
                raise error(f"{opt} {path} is an input of this command; choose another folder")
            if base not in probed:
                probed[base] = _probe_folder(base)
            if probed[base]:
                raise error(f"{opt} {path}: folder {base} is not writable ({probed[base]}); "
                            "choose another path")
            files += [(opt, path / name) for name in folders[opt]]
            continue
        if path.is_dir():
            raise error(f"{opt} {path}: is a folder; give a file path")
        parent = path.parent if str(path.parent) else Path(".")
        if opt in parents and not parent.exists():
            parent = _existing_ancestor(parent)
        if not parent.is_dir():
            what = " (a file has that name)" if parent.exists() else ""
            raise error(f"{opt} {path}: folder {parent} does not exist{what}; create it or choose "
                        "another path")
        if parent not in probed:
            probed[parent] = _probe_folder(parent)
        if probed[parent]:
            raise error(f"{opt} {path}: folder {parent} is not writable ({probed[parent]}); "
                        "choose another path")
        files.append((opt, path))
    seen: list[tuple[str, Path]] = []
    for opt, path in files:
        key = _stat_key(path)
        if (key is not None and key in input_keys) or any(_same(path, src) for src in inputs):
            raise error(f"{opt} {path} is an input of this command; choose another output path "
                        "(it would be overwritten)")
        for other, p in seen:
            if _same(path, p):
                same = f"the same file {path}" if other != opt else f"writing {path} twice"
                raise error(f"{opt} and {other} are {same}; give each output its own path")
        seen.append((opt, path))
    for opt, path in given.items():
        if opt in folders or not path.exists():
            continue
        if not overwrite and opt not in keep and opt not in replace:
            raise (exists_error or error)(f"{path} exists; pass --overwrite to replace it")
        why = _probe_file(path)
        if why:
            raise error(f"{opt} {path}: exists and cannot be written ({why}); choose another "
                        "path")


def check_not_inputs(outputs: Mapping[str, Optional[Path]], inputs: Iterable[Path],
                     error: Type[MapdbError] = InputError,
                     what: str = "an input of this command") -> None:
    """The clash check alone, for inputs known only after reading one (a flight's photos): no
    existing output is one of `inputs`."""
    keys = {k for k in map(_stat_key, inputs) if k is not None}
    for opt, path in outputs.items():
        if path is not None and keys and _stat_key(Path(path)) in keys:
            raise error(f"{opt} {path} is {what}; choose another output path (it would be "
                        "overwritten)")


# -- write failures ----------------------------------------------------------------------------
_ERRNO_TEXT = re.compile(r"errno = (\d+)")
_FULL = (errno.ENOSPC, errno.EDQUOT)


def _errno(exc: BaseException) -> Optional[int]:
    # h5py often reports the C library's errno only inside its message.
    if isinstance(getattr(exc, "errno", None), int):
        return exc.errno
    m = _ERRNO_TEXT.search(str(exc))
    if m:
        return int(m.group(1))
    if "No space left" in str(exc):
        return errno.ENOSPC
    return None


def is_enospc(exc: BaseException) -> bool:
    return _errno(exc) in _FULL


def write_error(exc: BaseException, path: Path, error: Type[MapdbError] = PackError,
                then: str = "run the same command again to resume") -> MapdbError:
    """A failed write as one clean line (NoSpaceError when the disk is full); `then` says how
    to go on. The library's own text is reduced to its first line (h5py's spans several)."""
    if isinstance(exc, MapdbError):
        return exc
    code = _errno(exc)
    if code in _FULL:
        return NoSpaceError(f"no space left on device writing {path}; free space and {then}")
    if code == errno.EFBIG:
        return NoSpaceError(f"file size limit reached writing {path} (ulimit -f, or the "
                            f"filesystem's largest file); raise it or write elsewhere, and {then}")
    # h5py's first line ends in a parenthetical of HDF5 internals: the line without it
    why = os.strerror(code) if code else re.sub(
        r"\s*\(.*$", "", (str(exc).splitlines() or [""])[0]) or type(exc).__name__
    return error(f"cannot write {path}: {why}; check the disk and {then}")


RESERVE_BLOCK = 1 << 20


def reserve(path: Path, nbytes: int) -> None:
    """Make sure `nbytes` more can be written at the end of `path`: write them (zeros), then cut
    the file back to its size. A full disk or a file size limit then stops a writer before a
    write that must not fail halfway (HDF5 cannot close a file whose flush failed). Raises
    OSError like the write would."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY)
    try:
        size = os.fstat(fd).st_size
        zeros = bytes(min(RESERVE_BLOCK, max(1, nbytes)))
        try:
            done = 0
            while done < nbytes:
                n = os.pwrite(fd, zeros[: min(len(zeros), nbytes - done)], size + done)
                done += n
        finally:
            os.ftruncate(fd, size)
    finally:
        os.close(fd)


# HDF5 cannot close a file whose write failed, and crashes at exit trying to flush it again; the
# CLI ends such a process without the library's exit handlers once its error line is out.
_HDF5_FAILED = [False]


def hdf5_write_failed() -> None:
    _HDF5_FAILED[0] = True


def hdf5_unclosable() -> bool:
    return _HDF5_FAILED[0]
