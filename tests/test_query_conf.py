"""The query configuration: one frozen record, refused once at start with one line naming the key."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from conftest import cli_run as run
from conftest import one_error_line
from mapdb.errors import InputError
from mapdb.fine import FineConf
from mapdb.query import QueryConf


def test_defaults_are_frozen_and_complete():
    c = QueryConf()
    assert c.top_k == 5 and c.matcher == "xfeat" and isinstance(c.fine, FineConf)
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.top_k = 3
    assert QueryConf.from_dict({}) == c
    assert set(c.to_dict()) == {f.name for f in dataclasses.fields(QueryConf)}
    assert all(help_ for _, _, help_ in QueryConf.describe())  # every key documented


def test_unknown_key_is_refused_naming_the_valid_ones():
    with pytest.raises(InputError) as e:
        QueryConf.from_dict({"top_kk": 3})
    msg = str(e.value)
    assert "'top_kk'" in msg and "valid keys:" in msg and "top_k" in msg and "\n" not in msg


@pytest.mark.parametrize("key,value,words", [
    ("sweep", "sometimes", ["sweep", "'auto'", "'always'", "'never'"]),
    ("matcher", "superglue", ["matcher", "'xfeat'", "'lighterglue'", "'sift'"]),
    ("top_k", 0, ["top_k", ">= 1"]),
    ("top_k", 2.5, ["top_k", "integer"]),
    ("top_k", True, ["top_k", "integer"]),
    ("gsd", -1.0, ["gsd", "> 0"]),
    ("distinct_ratio", 1.5, ["distinct_ratio", "<= 1"]),
    ("retrieval_only", "yes", ["retrieval_only", "true or false"]),
    ("fine", 3, ["fine", "mapping"]),
    ("head", "", ["head", "file path"]),
])
def test_bad_values_are_refused(key, value, words):
    with pytest.raises(InputError) as e:
        QueryConf.from_dict({key: value})
    assert all(w in str(e.value) for w in words), str(e.value)


def test_fine_sub_conf_is_checked_at_start():
    c = QueryConf.from_dict({"fine": {"top_k": 100, "ransac": "ransac"}})
    assert c.fine.top_k == 100 and c.fine.ransac == "ransac" and c.fine.nms_px == 5
    with pytest.raises(InputError, match="fine conf: unknown key.*'treshold'"):
        QueryConf.from_dict({"fine": {"treshold": 0.1}})
    with pytest.raises(InputError, match="fine conf: ransac must be one of"):
        QueryConf.from_dict({"fine": {"ransac": "magic"}})


def test_types_are_coerced_and_replace_validates():
    c = QueryConf.from_dict({"gsd": 1, "head": "h.pt"})
    assert c.gsd == 1.0 and isinstance(c.gsd, float) and c.head == Path("h.pt")
    assert c.replace(top_k=1).top_k == 1
    with pytest.raises(InputError):
        c.replace(top_k=-1)
    assert QueryConf.coerce(c) is c and QueryConf.coerce(None) == QueryConf()
    assert QueryConf(retrieval_only=True).min_verified == 0 and c.min_verified == 15


def test_cli_refuses_a_bad_conf_before_any_work(tmp_path):
    out = tmp_path / "fixes.csv"
    line = one_error_line(run("-q", "query", tmp_path / "none.h5", tmp_path, "-o", out,
                              "--conf", json.dumps({"windows": 0})))
    assert "'windows'" in line and "valid keys" in line
    assert not out.exists()
    conf_file = tmp_path / "q.json"
    conf_file.write_text(json.dumps({"sweep": "sometimes"}))
    line = one_error_line(run("-q", "query", tmp_path / "none.h5", tmp_path, "-o", out,
                              "--conf", conf_file))
    assert "sweep must be one of" in line


def test_cli_range_checks_options(tmp_path):
    res = run("-q", "query", tmp_path / "p.h5", tmp_path, "-o", tmp_path / "f.csv", "--top-k", "0")
    assert res.exit_code == 2 and "--top-k" in res.output and "Traceback" not in res.output
    res = run("-q", "query", tmp_path / "p.h5", tmp_path, "-o", tmp_path / "f.csv", "--gsd", "-1")
    assert res.exit_code == 2 and "--gsd" in res.output
