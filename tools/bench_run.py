"""Latency and sustained rate of `mapdb run` against a loopback autopilot.

A simulated flight's frames are written one by one into a fresh folder at `--rate` frames/s (as
a camera would), `mapdb run --source FOLDER --mavlink udpout:127.0.0.1:PORT` runs as a separate
process, and this script plays the autopilot on 127.0.0.1:PORT: it sends HEARTBEAT, ATTITUDE
(the body attitude of a camera fixed looking down, `--mount fixed`, that has the flight's true
camera attitude) and GLOBAL_POSITION_INT (the true height): the frames' priors; GPS_RAW_INT
(the true position, for mapdb's comparison); and it decodes every GPS_INPUT that comes back.
The first frame is a warm-up, localized alone (cold models and caches; its latency is
reported apart); the others are streamed at the rate. Reported over them: every fix mapdb made
arrived decoded (matched by time_usec = capture time); mapdb's own capture -> output latency
(median, p95) and the receive latency seen here; the sustained rate; the error of the received
positions against the truth; the machine's load.

    python tools/bench_run.py                      # the `mapdb demo` flight, 0.2 and 2 frames/s
    python tools/bench_run.py --rate 1 --work /tmp/b --markdown benchmarks/run_latency.md

Quote medians: the machine may be shared.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


from mapdb.link.priors import body_attitude  # noqa: E402


def demo_inputs(work: Path) -> tuple[Path, Path]:
    """The `mapdb demo` pack and flight (built once into `work`)."""
    from mapdb.build import build
    from mapdb.demo import sample_paths
    from mapdb.simulate import simulate

    pack, flight = work / "sample.h5", work / "flight"
    a, b = sample_paths()
    if not pack.is_file():
        build([a], pack, overwrite=True, progress=False)
    if not (flight / "flight.csv").is_file():
        simulate(b, flight, pattern="lawnmower", n_frames=20, alt_m=(90.0, 130.0), hfov_deg=60.0,
                 size=(640, 480), seed=7, overwrite=True)
    return pack, flight


class Autopilot:
    """The loopback autopilot: telemetry of the current frame out, GPS_INPUT in."""

    def __init__(self, port: int) -> None:
        from mapdb.link.mavlink import mavutil

        self.mu = mavutil()
        self.conn = self.mu.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                               source_component=1)
        self.truth: dict = {}
        self.received: list[tuple[float, object]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _telemetry(self) -> None:
        t, m = self.truth, self.conn.mav
        boot_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        m.heartbeat_send(self.mu.mavlink.MAV_TYPE_QUADROTOR,
                         self.mu.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
        if not t:
            return
        roll, pitch, yaw = (math.radians((v + 180.0) % 360.0 - 180.0) for v in
                            body_attitude(t["yaw_deg"], t["roll_deg"], t["pitch_deg"]))
        m.attitude_send(boot_ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
        m.global_position_int_send(boot_ms, int(t["lat"] * 1e7), int(t["lon"] * 1e7),
                                   int((300 + t["alt_agl_m"]) * 1000), int(t["alt_agl_m"] * 1000),
                                   0, 0, 0, int(t["yaw_deg"] * 100) % 36000)
        m.gps_raw_int_send(int(time.time() * 1e6), 3, int(t["lat"] * 1e7), int(t["lon"] * 1e7),
                           300000, 100, 100, 0, 0, 12)

    def _loop(self) -> None:
        next_tx = 0.0
        while not self.stop.is_set():
            if time.monotonic() >= next_tx and self.conn.clients:
                self._telemetry()
                next_tx = time.monotonic() + 0.05  # 20 Hz, as autopilots stream attitude
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None and msg.get_type() == "GPS_INPUT":
                self.received.append((time.time(), msg))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        self.conn.close()


def bench(pack: Path, flight: Path, work: Path, rate: float, port: int, threads: int,
          keep_all: bool = False) -> dict:
    """One run at `rate` frames/s (every frame localized with `keep_all`: the throughput when
    the localizer never waits); the measured numbers."""
    rows = list(csv.DictReader(open(flight / "flight.csv", newline="")))
    truth = {r["image"]: {k: float(r[k]) for k in ("lat", "lon", "alt_agl_m", "yaw_deg", "roll_deg",
                                                    "pitch_deg")} for r in rows}
    tag = f"{rate:g}" + ("_all" if keep_all else "")
    live = work / f"live_{tag}"
    shutil.rmtree(live, ignore_errors=True)
    live.mkdir(parents=True)
    stats, fixes = work / f"stats_{tag}.json", work / f"fixes_{tag}.csv"
    ap = Autopilot(port)
    load0 = os.getloadavg()[0]
    cmd = [sys.executable, "-m", "mapdb", "run", str(pack), "--source", str(live),
           "--mavlink", f"udpout:127.0.0.1:{port}", "--mount", "fixed", "--hfov", "60",
           "--stop-after-idle", f"{max(3.0, 2.0 / rate + 1.0):g}",
           "--stats", str(stats), "--fixes", str(fixes), "--threads", str(threads), "--overwrite"]
    cmd += ["--keep-all"] if keep_all else []
    proc = subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:  # the run logs "live: SOURCE -> PACK" once it watches the folder
        for line in proc.stdout:
            lines.append(line)
            if " live: " in line:
                ready.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if not ready.wait(120):
        proc.kill()
        raise SystemExit("mapdb run did not start:\n" + "".join(lines))
    time.sleep(0.5)

    def shoot(r: dict) -> None:
        ap.truth = truth[r["image"]]
        time.sleep(0.06)  # the autopilot's telemetry for this frame is out before its capture
        tmp = live / f".{r['image']}"
        shutil.copyfile(flight / r["image"], tmp)
        os.replace(tmp, live / r["image"])  # appears complete (a camera writing in place works too)

    # warm-up: the first frame is localized alone (models and caches are cold: minutes of a
    # real drone before takeoff); the clock of the streamed frames starts after its fix
    shoot(rows[0])
    end = time.time() + 300
    while time.time() < end and (not fixes.is_file() or len(fixes.read_text().splitlines()) < 2):
        time.sleep(0.05)
    t0 = time.time()
    for i, r in enumerate(rows[1:]):
        time.sleep(max(0.0, t0 + i / rate - time.time()))
        shoot(r)
    proc.wait(timeout=600)
    reader.join(timeout=5)
    time.sleep(0.5)
    ap.close()
    out = "".join(lines)
    if proc.returncode != 0:
        raise SystemExit(f"mapdb run failed:\n{out}")
    res = measure(json.loads(stats.read_text()), ap.received, truth, rate, out)
    res["keep_all"] = keep_all
    res["load_avg"] = (load0, os.getloadavg()[0])  # the machine's 1-min load before / after
    return res


def pct(values: list, q: float):
    return float(np.percentile(values, q)) if values else None


def measure(stats: dict, received: list, truth: dict, rate: float, out: str) -> dict:
    """Numbers over the streamed frames (the warm-up frame, seq 0, reported apart)."""
    from pyproj import Geod

    from mapdb.link.stats import FrameRecord, summary

    geod = Geod(ellps="WGS84")
    by_time = {msg.time_usec: (t_rx, msg) for t_rx, msg in received}
    frames = [f for f in stats["frames"] if f["seq"] > 0]
    ok = [f for f in frames if f["status"] == "ok"]
    rx_lat, diff, errs, missing = [], [], [], []
    for f in ok:
        key = int(round(f["capture_s"] * 1e6))
        if key not in by_time:
            missing.append(f["image"])
            continue
        t_rx, msg = by_time[key]
        rx_lat.append(1000 * (t_rx - f["capture_s"]))
        diff.append(1000 * (t_rx - f["capture_s"]) - f["latency_ms"])
        t = truth[f["image"]]
        errs.append(geod.inv(t["lon"], t["lat"], msg.lon / 1e7, msg.lat / 1e7)[2])
    recs = [FrameRecord(**{k: v for k, v in f.items() if k not in ("latency_ms", "wait_ms")})
            for f in frames]
    whole = stats["summary"]
    s = summary(recs, whole["frames_arrived"] - 1, whole["frames_dropped"])
    warm = [f for f in stats["frames"] if f["seq"] == 0]
    return dict(rate_in=rate, ok_fixes=len(ok), gps_input_received=len(received), missing=missing,
                mapdb=s, warmup_latency_ms=warm[0]["latency_ms"] if warm else None,
                rx_latency_ms_median=pct(rx_lat, 50), rx_latency_ms_p95=pct(rx_lat, 95),
                rx_minus_mapdb_ms_max=max(diff) if diff else None,
                rx_minus_mapdb_ms_min=min(diff) if diff else None,
                error_m_median=pct(errs, 50),
                summary_text="".join(out.strip().splitlines(True)[-4:]))


def markdown(results: list[dict], cmd: str) -> str:
    lines = ["# `mapdb run` latency and rate (loopback MAVLink)", "",
             f"Command: `{cmd}` (2-core shared CPU; quote medians).", "",
             "| frames in /s | localized / arrived (dropped) | ok fixes | GPS_INPUT received | "
             "latency median / p95 (mapdb) | receive latency median / p95 | rx - mapdb (ms) | "
             "sustained rate | error median | warm-up frame | load avg |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(v, fmt=".0f"):
        return "-" if v is None else format(v, fmt)

    for r in results:
        s = r["mapdb"]
        lines.append(
            f"| {r['rate_in']:g}{' (keep-all)' if r.get('keep_all') else ''} | "
            f"{s['frames_localized']} / {s['frames_arrived']} "
            f"({s['frames_dropped']}) | {r['ok_fixes']} | {r['gps_input_received']} "
            f"({len(r['missing'])} missing) | {f(s['latency_ms_median'])} / "
            f"{f(s['latency_ms_p95'])} ms | {f(r['rx_latency_ms_median'])} / "
            f"{f(r['rx_latency_ms_p95'])} ms | {f(r['rx_minus_mapdb_ms_min'], '.2f')} .. "
            f"{f(r['rx_minus_mapdb_ms_max'], '.2f')} | {f(s['rate_fps'], '.2f')} frames/s | "
            f"{f(r['error_m_median'], '.1f')} m | {f(r['warmup_latency_ms'])} ms | "
            f"{r['load_avg'][0]:.1f} / "
            f"{r['load_avg'][1]:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pack", type=Path, default=None)
    ap.add_argument("--flight", type=Path, default=None, help="folder holding flight.csv + frames")
    ap.add_argument("--work", type=Path, default=Path("bench_run_out"))
    ap.add_argument("--rate", type=float, action="append", default=None,
                    help="frames/s written (repeatable; default 0.2 and 2)")
    ap.add_argument("--keep-all-rate", type=float, default=5.0,
                    help="one more run at this rate localizing every frame (0: none)")
    ap.add_argument("--port", type=int, default=14561)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--markdown", type=Path, default=None)
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    pack, flight = (a.pack, a.flight) if a.pack and a.flight else demo_inputs(a.work)
    results = [bench(pack, flight, a.work, r, a.port, a.threads) for r in (a.rate or [0.2, 2.0])]
    if a.keep_all_rate > 0:
        results.append(bench(pack, flight, a.work, a.keep_all_rate, a.port, a.threads, True))
    for r in results:
        print(json.dumps({k: v for k, v in r.items() if k != "summary_text"}, indent=1))
    if a.markdown:
        a.markdown.write_text(markdown(results, " ".join(["python", "tools/bench_run.py"]
                                                          + sys.argv[1:])))


if __name__ == "__main__":
    main()
