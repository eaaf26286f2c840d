"""Latency and rate of a live run: one record per localized frame, a summary, a JSON file.

Latency = output time - capture time: from the frame's capture (see `mapdb.link.sources`) to
the moment its fix has been written to every output (MAVLink, NMEA, fixes.csv). It splits into
the wait (capture -> the localizer takes the frame) and the work (localize + send).
Sustained rate = frames localized per second between the first frame taken and the last fix
out: what the localizer keeps up with when frames arrive faster.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np


@dataclass
class FrameRecord:
    image: str
    status: str
    seq: int  # arrival number
    capture_s: float  # UNIX seconds
    start_s: float  # the localizer took it
    out_s: float  # its fix written everywhere
    localize_ms: float
    send_ms: float
    sent: list  # MAVLink message names sent for it
    gps_offset_m: Optional[float] = None  # distance to the autopilot's GPS, when it had one

    @property
    def latency_ms(self) -> float:
        return 1000.0 * (self.out_s - self.capture_s)

    @property
    def wait_ms(self) -> float:
        return 1000.0 * (self.start_s - self.capture_s)


def _pct(values: list[float], q: float) -> Optional[float]:
    return float(np.percentile(values, q)) if values else None


def summary(records: list[FrameRecord], arrived: int, dropped: int) -> dict:
    """Counts, latency percentiles (all frames and ok fixes) and the sustained rate."""
    lat = [r.latency_ms for r in records]
    ok = [r.latency_ms for r in records if r.status == "ok"]
    span = (records[-1].out_s - records[0].start_s) if records else 0.0
    gps = [r.gps_offset_m for r in records if r.gps_offset_m is not None]
    return dict(
        frames_arrived=arrived, frames_localized=len(records), frames_dropped=dropped,
        fixes_ok=len(ok),
        latency_ms_median=_pct(lat, 50), latency_ms_p95=_pct(lat, 95),
        latency_ms_max=max(lat) if lat else None,
        ok_latency_ms_median=_pct(ok, 50), ok_latency_ms_p95=_pct(ok, 95),
        wait_ms_median=_pct([r.wait_ms for r in records], 50),
        localize_ms_median=_pct([r.localize_ms for r in records], 50),
        send_ms_median=_pct([r.send_ms for r in records], 50),
        rate_fps=(len(records) - 1) / span if len(records) > 1 and span > 0 else None,
        gps_offset_m_median=_pct(gps, 50),
    )


def format_summary(s: dict) -> str:
    def f(v, fmt=".0f"):
        return "-" if v is None else format(v, fmt)

    lines = [f"frames: {s['frames_arrived']} arrived, {s['frames_localized']} localized, "
             f"{s['frames_dropped']} dropped (newer frame waiting); {s['fixes_ok']} ok fixes",
             f"latency capture -> output: median {f(s['latency_ms_median'])} ms, "
             f"p95 {f(s['latency_ms_p95'])} ms (wait {f(s['wait_ms_median'])}, localize "
             f"{f(s['localize_ms_median'])}, send {f(s['send_ms_median'], '.1f')})",
             f"sustained rate {f(s['rate_fps'], '.2f')} frames/s"]
    if s.get("gps_offset_m_median") is not None:
        lines.append(f"fix vs the autopilot's GPS: median {s['gps_offset_m_median']:.1f} m")
    return "\n".join(lines)


def write_stats(path: Path, records: list[FrameRecord], s: dict) -> None:
    rows = [{**asdict(r), "latency_ms": round(r.latency_ms, 2), "wait_ms": round(r.wait_ms, 2)}
            for r in records]
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"summary": s, "frames": rows}, indent=1) + "\n")
    tmp.replace(path)
