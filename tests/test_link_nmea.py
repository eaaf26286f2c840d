"""NMEA GGA + RMC: checksums, coordinates and times read back from the sentences, sent over UDP
and a serial port (a pseudo-terminal), unopenable targets as one line, write failures logged."""

from __future__ import annotations

import os
import socket
from datetime import datetime, timezone

import pytest

from mapdb.link.mavlink import LinkError
from mapdb.link.nmea import NmeaOut, checksum, gga, parse_target, rmc, sentences
from mapdb.types import Fix, Position, Status

WHEN = datetime(2024, 6, 1, 10, 0, 3, 250000, tzinfo=timezone.utc).timestamp()


def a_fix(lat=48.8444855, lon=-14.3956054, **kw) -> Fix:
    base = dict(alt_m=118.4, position=Position.CAMERA, sigma_e_m=2.0, sigma_n_m=2.0,
                cov_en_m2=0.0)
    return Fix("f.jpg", Status.OK, lat=lat, lon=lon, **{**base, **kw})


def parse(s: str) -> list[str]:
    """Fields of one sentence after checking its framing and checksum."""
    assert s.startswith("$") and s.endswith("\r\n")
    body, star, cs = s[1:-2].rpartition("*")
    assert star and cs == checksum(body), s
    return body.split(",")


def degrees(dm: str, hemi: str, deg_digits: int) -> float:
    v = int(dm[:deg_digits]) + float(dm[deg_digits:]) / 60.0
    return -v if hemi in "SW" else v


def test_checksum_of_a_textbook_sentence():
    assert checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") == "47"


def test_gga_and_rmc_read_back():
    f = a_fix()
    g = parse(gga(f, WHEN, accuracy_m=2.0, alt_msl_m=520.4))
    assert len(g) == 15 and g[0] == "GPGGA" and g[1] == "100003.25"
    assert degrees(g[2], g[3], 2) == pytest.approx(f.lat, abs=1e-7) and g[3] == "N"
    assert degrees(g[4], g[5], 3) == pytest.approx(f.lon, abs=1e-7) and g[5] == "W"
    assert (g[6], g[7], g[8], g[9], g[10]) == ("1", "10", "0.4", "520.4", "M")
    assert parse(gga(f, WHEN, 2.0, satellites=0))[7] == "00"
    r = parse(rmc(f, WHEN))
    assert len(r) == 13 and r[0] == "GPRMC" and (r[1], r[2], r[9], r[12]) == (
        "100003.25", "A", "010624", "A")
    assert degrees(r[3], r[4], 2) == pytest.approx(f.lat, abs=1e-7)
    assert r[7] == r[8] == ""  # speed and course: not measured by one fix
    south = parse(gga(a_fix(lat=-0.5, lon=179.99999999), WHEN, 25.0))
    assert (south[2], south[3], south[4], south[5], south[9]) == ("0030.00000", "S",
                                                                  "18000.00000", "E", "")


def test_unknown_altitude_and_accuracy():
    f = a_fix(sigma_e_m=None, sigma_n_m=None)
    g = parse(sentences(f, WHEN).split("\r\n")[0] + "\r\n")
    assert g[8] == "5.0" and g[9] == g[10] == ""  # 25 m conservative accuracy, no MSL height
    g = parse(sentences(f, WHEN, ground_amsl_m=402.0).split("\r\n")[0] + "\r\n")
    assert g[9] == "520.4"
    g = parse(sentences(a_fix(alt_amsl_m=733.25), WHEN).split("\r\n")[0] + "\r\n")
    assert (g[9], g[10]) == ("733.2", "M")  # a DEM pack's height of the camera


def test_targets_parse():
    assert parse_target("udp:127.0.0.1:10110") == ("udp", "127.0.0.1", 10110)
    assert parse_target("/dev/ttyUSB0") == ("serial", "/dev/ttyUSB0", 9600)
    assert parse_target("/dev/ttyUSB0:4800") == ("serial", "/dev/ttyUSB0", 4800)
    assert parse_target("serial:COM3:38400") == ("serial", "COM3", 38400)
    with pytest.raises(LinkError, match="udp:HOST:PORT"):
        parse_target("udp:127.0.0.1")


def test_over_udp_only_ok_fixes():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5)
    out = NmeaOut(f"udp:127.0.0.1:{rx.getsockname()[1]}")
    try:
        assert not out.send(Fix("x.jpg", Status.NO_MATCH), WHEN)
        assert out.send(a_fix(), WHEN)
        data = rx.recv(4096).decode("ascii")
    finally:
        out.close()
        rx.close()
    lines = [ln + "\r\n" for ln in data.split("\r\n") if ln]
    assert [parse(ln)[0] for ln in lines] == ["GPGGA", "GPRMC"]


def test_over_a_serial_port():
    master, slave = os.openpty()
    out = NmeaOut(f"{os.ttyname(slave)}:4800")
    try:
        assert out.send(a_fix(), WHEN)
        data = b""
        while data.count(b"\r\n") < 2:
            data += os.read(master, 1024)
    finally:
        out.close()
        os.close(master)
        os.close(slave)
    assert [parse(ln + "\r\n")[0] for ln in data.decode("ascii").split("\r\n") if ln] == [
        "GPGGA", "GPRMC"]


def test_unopenable_targets_are_one_line():
    with pytest.raises(LinkError) as e:
        NmeaOut("/dev/no-such-tty:4800")
    assert "cannot open serial port /dev/no-such-tty at 4800 baud" in str(e.value)
    assert "\n" not in str(e.value)
    with pytest.raises(LinkError, match="cannot resolve host"):
        NmeaOut("udp:no-such-host.invalid:10110")


def test_a_failing_write_is_logged_not_raised(caplog):
    out = NmeaOut("udp:127.0.0.1:10110")
    out._sock.close()  # the socket is gone (as after a network failure)
    assert not out.send(a_fix(), WHEN) and out.errors == 1
    assert "write failed" in caplog.text


def test_min_confidence_holds_unlikely_fixes_back_from_the_link_but_not_from_the_file(tmp_path):
    from dataclasses import replace

    import csv

    from mapdb.link import _Outputs

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    outs = _Outputs(None, f"udp:127.0.0.1:{rx.getsockname()[1]}", tmp_path / "fixes.csv", False,
                    None, 10, min_confidence=0.5)
    try:
        weak, strong = replace(a_fix(), image="weak.jpg", confidence=0.2), \
            replace(a_fix(), image="strong.jpg", confidence=0.9)
        assert outs.send(weak, WHEN, None) == []
        with pytest.raises(socket.timeout):
            rx.recv(4096)
        assert outs.send(strong, WHEN, None) == ["nmea"]
        assert rx.recv(4096).startswith(b"$GPGGA")
    finally:
        outs.close()
        rx.close()
    with open(tmp_path / "fixes.csv", newline="") as f:
        assert [r["image"] for r in csv.DictReader(f)] == ["weak.jpg", "strong.jpg"]


def test_by_default_a_fix_more_likely_wrong_than_right_is_not_sent(tmp_path):
    """A chance match at the wrong place can carry a tight ellipse; its confidence is what says
    so, and the autopilot never sees it (0 sends everything)."""
    from dataclasses import replace

    from mapdb.link import DEFAULT_MIN_CONFIDENCE, _Outputs

    assert DEFAULT_MIN_CONFIDENCE == 0.5
    outs = _Outputs(None, None, None, False, None, 10)
    try:
        assert outs.held_back(replace(a_fix(), confidence=0.07, sigma_e_m=10.0, sigma_n_m=10.0))
        assert not outs.held_back(replace(a_fix(), confidence=0.6))
        assert not outs.held_back(replace(a_fix(), confidence=None))  # no model: not withheld
    finally:
        outs.close()
    every = _Outputs(None, None, None, False, None, 10, min_confidence=0.0)
    assert not every.held_back(replace(a_fix(), confidence=0.07))
    every.close()
