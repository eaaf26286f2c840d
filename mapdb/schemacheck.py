"""A small JSON Schema (draft 2020-12) validator for the keywords mapdb's own schemas use.

The pack manifest is checked against `mapdb/data/manifest.schema.json` every time a pack opens;
the `jsonschema` package would be one more runtime dependency (with compiled ones of its own) on
a drone for ~20 keywords, so this module implements exactly those and refuses a schema that uses
any other (a keyword silently ignored would be a check silently skipped). The tests check that it
agrees with `jsonschema` on the shipped schema.
"""

from __future__ import annotations

import json
import math
import re
from functools import lru_cache
from importlib import resources
from typing import Any, Iterator

# Keywords that only annotate.
_ANNOTATIONS = {"$schema", "$id", "title", "description", "format", "$comment", "default",
                "examples", "$defs"}
_CHECKS = {"type", "enum", "const", "required", "properties", "additionalProperties",
           "propertyNames", "items", "minItems", "maxItems", "minimum", "maximum",
           "exclusiveMinimum", "exclusiveMaximum", "minLength", "maxLength", "pattern", "$ref",
           "allOf", "anyOf", "oneOf", "not"}
SUPPORTED = _ANNOTATIONS | _CHECKS

_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: (isinstance(v, int) and not isinstance(v, bool))
    or (isinstance(v, float) and v.is_integer()),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}


@lru_cache(maxsize=None)
def packaged_schema(name: str) -> str:
    """The text of a schema shipped in `mapdb/data/` (wheels have no `schemas/` folder)."""
    return resources.files("mapdb").joinpath("data", name).read_text(encoding="utf-8")


@lru_cache(maxsize=None)
def load(name: str) -> dict:
    """A packaged schema, parsed and checked to use only supported keywords (cached: do not
    modify it)."""
    return check_keywords(json.loads(packaged_schema(name)), name)


def check_keywords(schema: dict, name: str = "schema") -> dict:
    """`schema` itself, or ValueError naming the keywords this validator does not implement."""
    unsupported = sorted(set(_keywords(schema)) - SUPPORTED)
    if unsupported:
        raise ValueError(f"{name} uses keyword(s) {unsupported} this validator lacks")
    return schema


def _keywords(s: Any) -> Iterator[str]:
    if not isinstance(s, dict):
        return
    for k, v in s.items():
        yield k
        if k in ("properties", "$defs"):
            for sub in v.values():
                yield from _keywords(sub)
        elif k in ("allOf", "anyOf", "oneOf"):
            for sub in v:
                yield from _keywords(sub)
        elif k in ("items", "additionalProperties", "propertyNames", "not"):
            yield from _keywords(v)


def errors(instance: Any, schema: dict) -> list[tuple[str, str]]:
    """Every violation as (where, what): `where` is a dotted key path ('counts.tiles',
    'inputs[0].sha256'; '' = the whole document). [] = valid."""
    return list(_check(instance, schema, schema, ""))


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _type_name(v: Any) -> str:
    for name in ("null", "boolean", "integer", "number", "string", "array", "object"):
        if _TYPES[name](v):
            return name
    return type(v).__name__


def _check(v: Any, s: Any, root: dict, path: str) -> Iterator[tuple[str, str]]:
    if s is True or s is None:
        return
    if s is False:
        yield path, "is not allowed"
        return
    if "$ref" in s:
        ref = s["$ref"]
        if not ref.startswith("#/"):
            raise ValueError(f"only local $ref are supported, got {ref!r}")
        target: Any = root
        for part in ref[2:].split("/"):
            target = target[part]
        yield from _check(v, target, root, path)
    if "type" in s:
        types = s["type"] if isinstance(s["type"], list) else [s["type"]]
        if not any(_TYPES[t](v) for t in types):
            yield path, f"must be {' or '.join(types)}, not {_type_name(v)}"
            return  # the other keywords would only repeat it
    if "enum" in s and not any(_equal(v, e) for e in s["enum"]):
        yield path, f"must be one of {s['enum']}, not {v!r}"
    if "const" in s and not _equal(v, s["const"]):
        yield path, f"must be {s['const']!r}, not {v!r}"
    if _TYPES["number"](v):
        yield from _numeric(v, s, path)
    if isinstance(v, str):
        if "minLength" in s and len(v) < s["minLength"]:
            yield path, f"must have at least {s['minLength']} character(s)"
        if "maxLength" in s and len(v) > s["maxLength"]:
            yield path, f"must have at most {s['maxLength']} character(s)"
        if "pattern" in s and not re.search(s["pattern"], v):
            yield path, f"must match {s['pattern']}, not {v!r}"
    if isinstance(v, list):
        if "minItems" in s and len(v) < s["minItems"]:
            yield path, f"must have at least {s['minItems']} item(s), has {len(v)}"
        if "maxItems" in s and len(v) > s["maxItems"]:
            yield path, f"must have at most {s['maxItems']} item(s), has {len(v)}"
        if "items" in s:
            for i, item in enumerate(v):
                yield from _check(item, s["items"], root, f"{path}[{i}]")
    if isinstance(v, dict):
        for key in s.get("required", ()):
            if key not in v:
                yield _join(path, key), "is missing"
        props = s.get("properties", {})
        for key, item in v.items():
            if key in props:
                yield from _check(item, props[key], root, _join(path, key))
            elif "additionalProperties" in s:
                yield from _check(item, s["additionalProperties"], root, _join(path, key))
            if "propertyNames" in s:
                for _, what in _check(key, s["propertyNames"], root, ""):
                    yield _join(path, key), f"is not an allowed key ({what})"
    for sub in s.get("allOf", ()):
        yield from _check(v, sub, root, path)
    if "anyOf" in s and not any(not list(_check(v, sub, root, path)) for sub in s["anyOf"]):
        first = next(iter(_check(v, s["anyOf"][0], root, path)), (path, "matches no allowed form"))
        yield first
    if "oneOf" in s and sum(not list(_check(v, sub, root, path)) for sub in s["oneOf"]) != 1:
        yield path, "must match exactly one allowed form"
    if "not" in s and not list(_check(v, s["not"], root, path)):
        yield path, "matches a forbidden form"


def _numeric(v: float, s: dict, path: str) -> Iterator[tuple[str, str]]:
    if isinstance(v, float) and not math.isfinite(v):
        yield path, f"must be a finite number, not {v!r}"
        return
    if "minimum" in s and v < s["minimum"]:
        yield path, f"must be >= {s['minimum']}, not {v!r}"
    if "maximum" in s and v > s["maximum"]:
        yield path, f"must be <= {s['maximum']}, not {v!r}"
    if "exclusiveMinimum" in s and v <= s["exclusiveMinimum"]:
        yield path, f"must be > {s['exclusiveMinimum']}, not {v!r}"
    if "exclusiveMaximum" in s and v >= s["exclusiveMaximum"]:
        yield path, f"must be < {s['exclusiveMaximum']}, not {v!r}"


def _equal(a: Any, b: Any) -> bool:
    # JSON equality: 1 == 1.0 but True != 1
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    return a == b
