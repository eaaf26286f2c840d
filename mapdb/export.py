"""Track exports: GeoJSON (a point per fix + the track LineString) and KML. Atomic writes."""

from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import escape

from mapdb.types import Fix


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def _props(f: Fix) -> dict:
    return {"image": f.image, "status": f.status, "yaw_deg": f.yaw_deg, "inliers": f.inliers,
            "score": f.score, "tile": f.tile, "x": f.x, "y": f.y, "crs": f.crs, "ms_total": f.ms_total}


def geojson(fixes: list[Fix]) -> dict:
    ok = [f for f in fixes if f.status == "ok"]
    features = [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [f.lon, f.lat]},
                 "properties": _props(f)} for f in ok]
    if len(ok) >= 2:
        features.append({"type": "Feature", "properties": {"name": "track", "frames": len(ok)},
                         "geometry": {"type": "LineString",
                                      "coordinates": [[f.lon, f.lat] for f in ok]}})
    return {"type": "FeatureCollection", "features": features}


def write_geojson(fixes: list[Fix], path: Path) -> None:
    _atomic_write(path, json.dumps(geojson(fixes), indent=1))


def write_kml(fixes: list[Fix], path: Path) -> None:
    ok = [f for f in fixes if f.status == "ok"]
    marks = "\n".join(
        f"<Placemark><name>{escape(f.image)}</name><description>inliers {f.inliers}</description>"
        f"<Point><coordinates>{f.lon:.8f},{f.lat:.8f},0</coordinates></Point></Placemark>" for f in ok)
    line = ""
    if len(ok) >= 2:
        coords = " ".join(f"{f.lon:.8f},{f.lat:.8f},0" for f in ok)
        line = (f"<Placemark><name>track</name><LineString><tessellate>1</tessellate>"
                f"<coordinates>{coords}</coordinates></LineString></Placemark>")
    _atomic_write(path, '<?xml version="1.0" encoding="UTF-8"?>\n'
                  '<kml xmlns="http://www.opengis.net/kml/2.2"><Document><name>mapdb track</name>\n'
                  f"{marks}\n{line}\n</Document></kml>\n")
