"""`mapdb info` and `mapdb verify` read and never write: on files that are no pack they are one
line and change nothing; on a good pack they leave it byte for byte as it was."""

from __future__ import annotations

import pytest

from .conftest import Snapshot, cli, error_line

NOT_PACKS = {
    "a-folder": lambda t, w: (t / "d.h5").mkdir() or t / "d.h5",
    "missing": lambda t, w: t / "none.h5",
    "empty-file": lambda t, w: (t / "e.h5").write_bytes(b"") or t / "e.h5",
    "a-geotiff": lambda t, w: w.tif,
    "random-bytes": lambda t, w: (t / "r.h5").write_bytes(bytes(range(256)) * 64) or t / "r.h5",
    "hdf5-magic-then-junk": lambda t, w: (t / "m.h5").write_bytes(
        b"\x89HDF\r\n\x1a\n" + bytes(4000)) or t / "m.h5",
}


@pytest.mark.parametrize("command,make", [(c, m) for c in ("info", "verify")
                                          for m in NOT_PACKS.values()],
                         ids=[f"{c}.inputs.{k}" for c in ("info", "verify") for k in NOT_PACKS])
def test_not_a_pack_is_one_line(command, make, world, tmp_path, snap):
    path = make(tmp_path, world)
    s = snap()
    line = error_line(cli(command, path))
    assert str(path) in line
    s.assert_unchanged()


@pytest.mark.parametrize("case_id", ["info.inputs.pack-unchanged", "verify.inputs.pack-unchanged"])
def test_a_good_pack_is_left_as_it_was(case_id, world):
    s = Snapshot(world.root)
    r = cli(case_id.split(".")[0], world.pack)
    assert r.exit_code == 0, r.output
    s.assert_unchanged()
