"""#12 §4: bounded work. Every numeric CLI option is range-checked at parse time against the
range its --help states (a usage error, exit 2, no traceback, nothing written); the query's
typed settings (--conf) refuse out-of-range values naming the range; `mapdb build` prints its
plan (tiles, pack size, memory, time) and refuses one the machine cannot take unless --force,
counting tiles arithmetically; `--device cuda` without CUDA is one line."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import pytest

from mapdb import plan as plan_mod
from mapdb.errors import InputError

from ._util_pack import cli, one_line, scene, snapshot


@pytest.fixture(scope="session")
def sc(tmp_path_factory):
    return scene(tmp_path_factory)


# -- every option, parse time ----------------------------------------------------------------

BAD = {
    "build": [
        ("--tile-px", "63"), ("--tile-px", "8192"), ("--tile-px", "100"), ("--tile-px", "-1"),
        ("--tile-px", "65536"), ("--overlap", "-0.1"), ("--overlap", "0.95"),
        ("--overlap", "0.99"), ("--overlap", "nan"), ("--min-valid", "-0.1"),
        ("--min-valid", "1.5"), ("--batch-size", "0"), ("--batch-size", "-1"),
        ("--batch-size", "257"), ("--gsd", "0"), ("--gsd", "-1"), ("--gsd", "1e-4"),
        ("--gsd", "1e5"), ("--gsd", "a,b"), ("--gsd", "nan"), ("--gsd", "inf"),
        ("--gsd", ",".join(str(0.5 + i / 10) for i in range(17))), ("--dem-scale", "0"),
        ("--dem-scale", "-1"), ("--threads", "0"), ("--threads", "5000"), ("--bands", "0,1,2"),
        ("--bands", "a"),
    ],
    "query": [
        ("--top-k", "0"), ("--top-k", "101"), ("--top-k", "-1"), ("--gsd", "-1"), ("--gsd", "0"),
        ("--gsd", "5000"), ("--gsd", "nan"), ("--min-inliers", "3"), ("--min-inliers", "20000"),
        ("--rotations", "0"), ("--rotations", "73"), ("--hfov", "0"), ("--hfov", "180"),
        ("--hfov", "-5"), ("--focal-px", "0"), ("--focal-px", "-3"), ("--fps", "0"),
        ("--fps", "-1"), ("--fps", "5000"), ("--fps", "x"), ("--time-offset", "1e12"),
        ("--threads", "0"), ("--prior", "91,0,10"), ("--prior", "0,0,-5"), ("--prior", "a"),
    ],
    "run": [
        ("--top-k", "0"), ("--hfov", "200"), ("--alt", "0"), ("--alt", "-1"),
        ("--max-frames", "0"), ("--mavlink-sysid", "0"), ("--mavlink-sysid", "256"),
        ("--camera-yaw", "1000"), ("--ground-amsl", "-10000"), ("--stop-after-idle", "-1"),
    ],
    "simulate": [
        ("--size", "10x10"), ("--size", "100000x100"), ("--size", "abc"), ("--size", "0x0"),
        ("--alt", "0"), ("--alt", "-5"), ("--alt", "1e6"), ("--alt", "140:100"),
        ("--alt", "a:b"), ("--frames", "0"), ("--frames", "-1"), ("--frames", "10000000"),
        ("--hfov", "0"), ("--hfov", "179"), ("--length-m", "0"), ("--length-m", "-1"),
        ("--seed", "-1"), ("--tilt", "31"), ("--attitude-noise", "-1"),
    ],
    "flight": [("--fps", "0"), ("--hfov", "0"), ("--focal-px", "-1"), ("--time-offset", "nan")],
    "demo": [("--threads", "0")],
}
CASES = [(cmd, opt, val) for cmd, bad in BAD.items() for opt, val in bad]


def _argv(cmd: str, d: Path) -> list:
    """The command's required arguments, as paths inside `d` (they need not exist: a bad
    option is refused before any is opened)."""
    return {"build": ["build", d / "in.tif", "-o", d / "p.h5"],
            "query": ["query", d / "p.h5", d / "flight.csv", "-o", d / "fixes.csv"],
            "run": ["run", d / "p.h5", "--source", d],
            "simulate": ["simulate", d / "in.tif", "-o", d / "flight"],
            "flight": ["flight", d / "flight.csv", "-o", d / "out.csv"],
            "demo": ["demo", "-o", d / "demo"]}[cmd]


@pytest.mark.parametrize("cmd,opt,val", CASES, ids=[f"{c} {o} {v}"[:48] for c, o, v in CASES])
def test_a_bad_value_is_a_usage_error_before_anything(tmp_path, cmd, opt, val):
    (tmp_path / "in.tif").write_bytes(b"placeholder")  # an input that must stay untouched
    before = snapshot(tmp_path)
    res = cli(*_argv(cmd, tmp_path), opt, val)
    assert res.exit_code == 2, (res.exit_code, res.output)
    assert "Traceback" not in res.output
    assert f"Invalid value for '{opt}'" in res.stderr, res.stderr
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("cmd,ranges", [
    ("build", ["64<=x<=4096", "0<=x<=0.9", "0<=x<=1", "1<=x<=256", "[0.01, 10000]", "16 levels"]),
    ("query", ["1<=x<=100", "0<x<=1000", "4<=x<=10000", "1<=x<=72", "1<=x<=179", "(0, 1000]"]),
    ("simulate", ["[32, 8192]", "[1, 10000]", "1<=x<=100000", "5<=x<=150"]),
    ("run", ["1<=x<=255", "-360<=x<=360", "0<x<=100000"]),
])
def test_help_states_the_ranges(cmd, ranges):
    text = " ".join(cli(cmd, "--help").output.split())  # click wraps lines
    for r in ranges:
        assert r in text, (cmd, r)


def test_good_edge_values_still_parse(tmp_path):
    """The ends of each range are accepted (refused later only for the missing input)."""
    res = cli("-q", "build", tmp_path / "in.tif", "-o", tmp_path / "p.h5", "--tile-px", 4096,
              "--overlap", 0.9, "--batch-size", 256, "--gsd", "0.01,10000", "--min-valid", 1)
    assert res.exit_code == 1 and "no such file" in res.stderr, res.output


# -- the typed settings (--conf) ---------------------------------------------------------------

CONF_BAD = [
    ({"top_k": 0}, "top_k", ">= 1 and <= 100"), ({"top_k": 101}, "top_k", "<= 100"),
    ({"rerank_m": 100000}, "rerank_m", "<= 1000"), ({"tile_cache": 0}, "tile_cache", ">= 1"),
    ({"dense_cache": 10 ** 9}, "dense_cache", "<= 65536"), ({"gsd": -1}, "gsd", "> 0"),
    ({"gsd": 1e6}, "gsd", "<= 1000"), ({"rotations": 100}, "rotations", "<= 72"),
    ({"fine_max_up": 100}, "fine_max_up", "<= 16"),
    ({"decode_max_side": 10 ** 6}, "decode_max_side", "<= 16384"),
    ({"fine": {"max_iters": 10 ** 9}}, "max_iters", "<= 1e+06"),
    ({"fine": {"top_k": 0}}, "top_k", ">= 1"), ({"min_inliers": 2}, "min_inliers", ">= 4"),
]


@pytest.mark.parametrize("values,key,rng", CONF_BAD, ids=[json.dumps(v)[:40] for v, _, _ in CONF_BAD])
def test_a_conf_file_out_of_range_is_one_line_naming_the_range(tmp_path, values, key, rng):
    conf = tmp_path / "conf.json"
    conf.write_text(json.dumps(values))
    before = snapshot(tmp_path)
    line = one_line(cli("-q", "query", tmp_path / "p.h5", tmp_path / "f.csv", "-o",
                        tmp_path / "fixes.csv", "--conf", conf))
    assert f"{key} must be" in line and rng in line, line
    assert snapshot(tmp_path) == before


def test_every_integer_setting_is_bounded():
    import dataclasses
    import typing

    from mapdb.fine import FineConf
    from mapdb.query.conf import QueryConf

    for cls in (QueryConf, FineConf):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if hints[f.name] in (int, typing.Optional[int]):
                assert f.metadata["max"] is not None, (cls.__name__, f.name)


# -- the build plan ----------------------------------------------------------------------------


@pytest.mark.parametrize("gsd,tile_px,overlap,bounds,inputs", [
    ([0.5], 256, 0.5, None, 1), ([0.5, 1.0, 2.0], 128, 0.25, None, 1), ([0.7], 64, 0.9, None, 1),
    ([0.5], 96, 0.0, (15.0005, 45.139, 15.002, 45.141), 1), ([0.5, 1.5], 160, 0.5, None, 2),
    ([0.5], 96, 0.0, (15.000, 45.10, 15.002, 45.13), 1),  # outside the map: both refuse
])
def test_tiles_are_counted_as_they_are_planned(sc, gsd, tile_px, overlap, bounds, inputs):
    from mapdb import tiling

    mosaics = [tiling.open_mosaic(p) for p in (sc["map"], sc["later"])[:inputs]]
    crs = tiling.working_crs(mosaics)
    args = (mosaics, crs, gsd, tile_px, overlap, bounds)
    try:
        specs = tiling.plan_tiles(*args)
    except InputError:
        with pytest.raises(InputError):
            tiling.count_tiles(*args)
        return
    counts = tiling.count_tiles(*args)
    assert sum(counts) == len(specs) > 0
    if bounds is not None:  # a real clip: fewer than the whole map
        assert sum(counts) < sum(tiling.count_tiles(mosaics, crs, gsd, tile_px, overlap))
    assert counts == [sum(s.level == i for s in specs) for i in range(len(gsd))]


def test_a_huge_plan_is_refused_cheaply(sc, tmp_path):
    """--gsd 1e-4 over a 256 m map: 4 x 10^8 tiles, counted, never listed."""
    from mapdb.build import build

    tracemalloc.start()
    try:
        with pytest.raises(plan_mod.PlanError, match="build refused: the pack needs") as e:
            build([sc["map"]], tmp_path / "p.h5", gsd=[1e-4], tile_px=256, progress=False)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200e6, peak  # the list of 4 x 10^8 tiles would be ~180 GB
    assert "--force" in str(e.value) and "(400,040,001 tiles of 256 px)" in str(e.value)
    assert list(tmp_path.iterdir()) == []


def test_the_cli_refuses_a_plan_too_big_for_the_machine(sc, tmp_path):
    gsds = ",".join(f"{0.01 + i * 0.001:g}" for i in range(16))  # every level in range
    line = one_line(cli("-q", "build", sc["map"], "-o", tmp_path / "p.h5", "--gsd", gsds,
                        "--tile-px", 64, "--overlap", 0.9))
    assert "build refused" in line and "--force" in line
    assert list(tmp_path.iterdir()) == []


def _no_disk(monkeypatch, free=10_000):
    import collections

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(plan_mod.shutil, "disk_usage", lambda p: usage(free, 0, free))


def test_no_disk_refuses_in_the_library(sc, tmp_path, monkeypatch):
    from mapdb.build import build

    _no_disk(monkeypatch)
    with pytest.raises(plan_mod.PlanError, match="on disk and 10 KB is free"):
        build([sc["map"]], tmp_path / "p.h5", tile_px=256, progress=False, threads=1)
    assert list(tmp_path.iterdir()) == []


def test_no_memory_refuses_with_one_line(sc, tmp_path, monkeypatch):
    monkeypatch.setattr(plan_mod, "available_memory", lambda: 50_000_000)
    line = one_line(cli("-q", "build", sc["map"], "-o", tmp_path / "p.h5", "--tile-px", 256))
    assert "of memory and 50 MB is available" in line and "--force" in line
    assert list(tmp_path.iterdir()) == []


def test_the_cli_prints_the_plan_and_force_builds_what_it_refused(sc, tmp_path, monkeypatch):
    from mapdb.pack import Pack

    _no_disk(monkeypatch)  # the estimate says no; the user knows better
    res = cli("build", sc["map"], "-o", tmp_path / "p.h5", "--tile-px", 256, "--threads", 1,
              "--force")
    assert res.exit_code == 0, res.output
    plan = [ln for ln in res.stderr.splitlines() if "plan: " in ln]
    assert len(plan) == 1, res.stderr
    assert "30 candidate tiles of 256 px (30 at 0.5 m/px)" in plan[0]  # 16 kept, as sc["pack"]
    for word in ("pack ~", "peak memory ~", "time ~", "measured on"):
        assert word in plan[0]
    assert any("--force: building although the pack needs" in ln for ln in res.stderr.splitlines())
    with Pack(tmp_path / "p.h5") as p:
        assert p.n == 16


def test_the_estimate_is_near_the_real_pack(sc):
    """The sample pack against its own plan: the size estimate within a factor of 2."""
    from mapdb.pack import Pack

    with Pack(sc["pack"]) as p:
        m = p.manifest["models"]["backbone"]
        est = plan_mod.make_plan([p.n], p.levels, p.tile_px, 8, global_dim=m["global_dim"],
                                 dense_dim=m["dense_dim"], dense_stride=m["dense_stride"],
                                 out_dir=sc["dir"])
    real = sc["pack"].stat().st_size
    assert real / 2 < est.pack_bytes < real * 2, (real, est.pack_bytes)


# -- --device ----------------------------------------------------------------------------------


def _no_cuda():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")


@pytest.mark.parametrize("cmd", ["build", "query"])
def test_device_cuda_without_cuda_is_one_line(sc, tmp_path, cmd):
    _no_cuda()
    args = (["build", sc["map"], "-o", tmp_path / "p.h5", "--tile-px", 256] if cmd == "build"
            else ["query", sc["pack"], sc["flight"], "-o", tmp_path / "f.csv"])
    line = one_line(cli("-q", *args, "--device", "cuda"))
    assert "--device cuda: CUDA is not available" in line and "--device cpu" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("device,words", [("cuda:7", "CUDA"), ("mps", "cpu or cuda"),
                                          ("warp-drive", "not a torch device")])
def test_check_device_refuses_what_torch_cannot_use(device, words):
    from mapdb.extract import check_device

    if device.startswith("cuda"):
        _no_cuda()
    with pytest.raises(InputError, match=words):
        check_device(device)
