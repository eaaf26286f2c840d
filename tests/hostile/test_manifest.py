"""#12 §2: a pack's manifest is validated against its JSON schema when the pack opens. A missing
or ill-typed key is one line naming the key and the file (ManifestError), for every command
that opens a pack; never a KeyError traceback later. The schema ships inside the package."""

from __future__ import annotations

import json

import pytest

from mapdb import pack as pk
from mapdb import schemacheck
from mapdb.errors import ManifestError, PackError
from mapdb.pack import Pack

from ._util_pack import ROOT, cli, copy_pack, edit_manifest, one_line, scene

SCHEMA = json.loads((ROOT / "schemas" / "manifest.schema.json").read_text())
REQUIRED = SCHEMA["required"]


@pytest.fixture(scope="session")
def sc(tmp_path_factory):
    return scene(tmp_path_factory)


@pytest.fixture(scope="session")
def manifest(sc) -> dict:
    with Pack(sc["pack"]) as p:
        return json.loads(json.dumps(p.manifest))


def _set(path: str, value):
    """An edit setting a dotted key (value DELETE removes it)."""
    def edit(m):
        *parents, last = path.split(".")
        d = m
        for k in parents:
            d = d[int(k)] if isinstance(d, list) else d[k]
        if value is DELETE:
            del d[last]
        else:
            d[last] = value
    return edit


DELETE = object()

ILL_TYPED = [
    ("tile_px", "256", "tile_px", "must be integer"),
    ("tile_px", 0, "tile_px", "must be >= 1"),
    ("levels", [], "levels", "must have at least 1 item"),
    ("levels", [0.5, -1], "levels[1]", "must be > 0"),
    ("levels", "0.5", "levels", "must be array"),
    ("crs_wkt", 7, "crs_wkt", "must be string"),
    ("crs_wkt", "", "crs_wkt", "must have at least 1 character"),
    ("overlap", 1.0, "overlap", "must be < 1"),
    ("schema_version", 7, "schema_version", "must be one of"),
    ("jpeg_quality", 0, "jpeg_quality", "must be >= 1"),
    ("area_km2", -1, "area_km2", "must be >= 0"),
    ("created", "yesterday", "created", "must match"),
    ("counts.tiles", DELETE, "counts.tiles", "is missing"),
    ("index.kind", "bogus", "index.kind", "must be one of"),
    ("models.backbone.global_dim", DELETE, "models.backbone.global_dim", "is missing"),
    ("inputs", [], "inputs", "must have at least 1 item"),
    ("inputs.0.sha256", "xyz", "inputs[0].sha256", "must match"),
    ("checksums.imagery/jpeg", "nothex", "checksums.imagery/jpeg", "must match"),
    ("models", None, "models", "must be object"),
]


@pytest.mark.parametrize("key", REQUIRED)
def test_a_missing_required_key_is_one_line_naming_it(sc, tmp_path, key):
    pack = copy_pack(sc["pack"], tmp_path)
    edit_manifest(pack, _set(key, DELETE))
    line = one_line(cli("-q", "info", pack))
    assert f"manifest key '{key}' is missing" in line and str(pack) in line, line
    assert "rebuild" in line


@pytest.mark.parametrize("key,value,where,what", ILL_TYPED,
                         ids=[f"{k}={v!r}"[:40] for k, v, _, _ in ILL_TYPED])
def test_an_ill_typed_key_is_one_line_naming_it(sc, tmp_path, key, value, where, what):
    pack = copy_pack(sc["pack"], tmp_path)
    edit_manifest(pack, _set(key, value))
    with pytest.raises(ManifestError) as e:
        Pack(pack)
    msg = str(e.value)
    assert f"manifest key '{where}' {what}" in msg and str(pack) in msg, msg
    assert "\n" not in msg


@pytest.mark.parametrize("command", ["query", "verify", "run"])
def test_every_command_that_opens_a_pack_refuses_it_in_one_line(sc, tmp_path, command):
    pack = copy_pack(sc["pack"], tmp_path)
    edit_manifest(pack, _set("levels", DELETE))
    args = {"query": ["query", pack, sc["flight"], "-o", tmp_path / "f.csv"],
            "verify": ["verify", pack],
            "run": ["run", pack, "--source", sc["flight"].parent, "--existing",
                    "--stop-after-idle", 0]}[command]
    line = one_line(cli("-q", *args))
    assert "manifest key 'levels' is missing" in line
    assert not (tmp_path / "f.csv").exists()


def test_a_manifest_that_is_not_an_object(sc, tmp_path):
    pack = copy_pack(sc["pack"], tmp_path)
    edit_manifest(pack, lambda m: ["not", "an", "object"])
    with pytest.raises(ManifestError, match="not a JSON object"):
        Pack(pack)


def test_manifest_error_is_a_pack_error_with_exit_status_1():
    assert issubclass(ManifestError, PackError) and ManifestError.exit_code == 1


# -- the schema and its validator ------------------------------------------------------------


def test_the_packaged_schema_is_the_documented_one():
    shipped = ROOT / "mapdb" / "data" / "manifest.schema.json"
    assert shipped.read_bytes() == (ROOT / "schemas" / "manifest.schema.json").read_bytes()
    assert schemacheck.packaged_schema(pk.MANIFEST_SCHEMA) == shipped.read_text()
    assert tuple(REQUIRED) == pk.REQUIRED_MANIFEST_KEYS
    assert 3 in SCHEMA["properties"]["schema_version"]["enum"]


def test_the_validator_refuses_a_keyword_it_does_not_check():
    schemacheck.load(pk.MANIFEST_SCHEMA)  # the shipped schema uses only supported keywords
    with pytest.raises(ValueError, match="uniqueItems"):
        schemacheck.check_keywords({"type": "object", "properties": {
            "a": {"type": "array", "uniqueItems": True}}})


def test_the_validator_agrees_with_jsonschema(manifest):
    jsonschema = pytest.importorskip("jsonschema")
    ref = jsonschema.Draft202012Validator(SCHEMA)
    cases = [_set(k, DELETE) for k in REQUIRED] + [_set(k, v) for k, v, _, _ in ILL_TYPED]
    assert ref.is_valid(manifest) and schemacheck.errors(manifest, SCHEMA) == []
    for edit in cases:
        m = json.loads(json.dumps(manifest))
        edit(m)
        assert not ref.is_valid(m)
        assert schemacheck.errors(m, SCHEMA), m
