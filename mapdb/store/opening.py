"""Opening a finished pack, and refusing anything it cannot trust: not HDF5, truncated,
unfinished, another schema version, missing datasets, a manifest that does not validate against
its schema, a dense encoding its schema version does not allow, columns of unequal lengths."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py

from mapdb import __version__
from mapdb.errors import ManifestError, PackError
from mapdb.store.layout import (COLUMNS, CRC, DATASETS, DENSE_SCALE, FORMAT, MANIFEST_SCHEMA,
                                READABLE_VERSIONS, row_datasets)


def open_finished(path: Path) -> tuple[h5py.File, dict, int]:
    """The finished pack at `path` opened read-only and checked: (file, manifest, schema
    version). PackError (ManifestError for the manifest) naming the file and the fix if not."""
    if not path.exists():
        raise PackError(f"{path}: no such pack; build it with `mapdb build ... -o {path}`")
    if path.is_dir():
        raise PackError(f"{path} is a directory, not a pack file")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise PackError(f"{path} is not a mapdb pack or is corrupt; rebuild it with "
                        f"`mapdb build`") from None
    try:
        manifest, version = check_finished(f, path)
    except BaseException:
        f.close()
        raise
    return f, manifest, version


def check_finished(f: h5py.File, p: Path) -> tuple[dict, int]:
    """(manifest, schema version) of an open pack file that passes every check on open."""
    if f.attrs.get("format") != FORMAT:
        raise PackError(f"{p} is not a mapdb pack or is corrupt; rebuild it with `mapdb build`")
    version = int(f.attrs.get("schema_version", -1))
    if version not in READABLE_VERSIONS:
        raise PackError(f"{p} has pack schema version {version} but this mapdb "
                        f"({__version__}) reads versions {list(READABLE_VERSIONS)}; rebuild the pack "
                        f"with this mapdb (`mapdb build ... -o {p} --overwrite`)")
    if f.attrs.get("state") != "complete":
        raise PackError(f"{p} is an unfinished build; run the same `mapdb build` command "
                        f"again to resume it")
    try:
        manifest = json.loads(f.attrs["manifest"])
    except (KeyError, ValueError, TypeError):
        raise PackError(f"{p} has no readable manifest; the pack is corrupt, "
                        f"rebuild it") from None
    validate_manifest(manifest, p)
    missing = [n for n in DATASETS + ((CRC,) if version >= 3 else ()) if n not in f]
    if missing:
        raise PackError(f"{p} lacks dataset(s) {', '.join('/' + n for n in missing)}; the pack "
                        f"is corrupt, rebuild it")
    dense = f[COLUMNS["dense"][0]]
    if dense.dtype.kind not in "fiu" or (dense.dtype.kind in "iu") != (DENSE_SCALE in f) \
            or (dense.dtype.kind in "iu" and version < 4):
        raise PackError(f"{p} has /{COLUMNS['dense'][0]} of dtype {dense.dtype} "
                        f"{'with' if DENSE_SCALE in f else 'without'} /{DENSE_SCALE} in a "
                        f"schema {version} pack; the pack is corrupt, rebuild it")
    rows = {n: f[n].shape[0] for n in row_datasets(f)}
    if len(set(rows.values())) != 1:
        raise PackError(f"{p} has columns of different lengths {rows}; the pack is corrupt, "
                        f"rebuild it")
    return manifest, version


def validate_manifest(manifest: Any, path: Path) -> None:
    """One ManifestError naming the first key that does not validate against the schema."""
    from mapdb import schemacheck

    if not isinstance(manifest, dict):
        raise ManifestError(f"{path}: the manifest is not a JSON object; the pack is corrupt, "
                            f"rebuild it")
    problems = schemacheck.errors(manifest, schemacheck.load(MANIFEST_SCHEMA))
    if problems:
        where, what = problems[0]
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise ManifestError(f"{path}: manifest key {where!r} {what}{more} "
                            f"(mapdb/data/{MANIFEST_SCHEMA}); the pack is corrupt or was not "
                            f"written by mapdb: rebuild it")
