"""One root exception, narrow subclasses that also inherit a builtin.

Messages name the offending file or value and say how to fix it; the CLI prints them as one line.
"""


class MapdbError(Exception):
    """Root of every error mapdb raises on purpose."""

    exit_code = 1  # the CLI's exit status for this error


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


class ManifestError(PackError):
    """A pack's manifest does not validate against `manifest.schema.json` (a key missing or of
    the wrong type): the pack cannot be trusted and is refused at open."""


class DamagedPackError(PackError):
    """Stored pack data failed its checksum or could not be read (a damaged disk, a bad copy):
    the CLI exits with status 3 and asks for `mapdb verify`."""

    exit_code = 3


class DamagedTileError(DamagedPackError):
    """One tile's stored rows failed their CRC or could not be read; the query skips the tile."""

    def __init__(self, tile: int, message: str) -> None:
        super().__init__(message)
        self.tile = tile


class ClusterError(MapdbError, ConnectionError):
    """A Dask scheduler cannot be reached, or its workers cannot build this pack."""
