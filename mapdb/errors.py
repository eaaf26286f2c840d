"""One root exception, narrow subclasses that also inherit a builtin.

Messages name the offending file or value and say how to fix it; the CLI prints them as one line.
"""


class MapdbError(Exception):
    """Root of every error mapdb raises on purpose."""


class InputError(MapdbError, ValueError):
    """A user input (file, option, value) is unusable."""


class GeorefError(InputError):
    """A raster has no CRS/georeference, or inputs do not overlap the requested area."""


class RasterReadError(MapdbError, OSError):
    """A raster file is unreadable or truncated."""


class PackError(MapdbError, OSError):
    """A pack is missing, corrupt, from another schema/model version, or cannot be written."""


class PackExistsError(PackError):
    """The output pack exists and --overwrite was not given."""


class WeightsError(MapdbError, FileNotFoundError):
    """A weights file is missing or its checksum does not match."""


class FlightError(InputError):
    """A flight folder or CSV is unusable as a whole (a bad single frame is a per-frame status)."""


class NoSpaceError(PackError):
    """The disk filled up while writing."""


class FrameError(MapdbError):
    """One frame cannot be localized; carries its per-frame `Status`. Never stops a flight: the
    query turns it into that frame's row."""

    def __init__(self, status, message: str) -> None:
        super().__init__(message)
        self.status = status


class ClusterError(MapdbError, ConnectionError):
    """A Dask scheduler cannot be reached, or its workers cannot build this pack."""
