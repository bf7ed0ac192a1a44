"""dzc: processing system for digital zenith cameras.

Frames -> stars -> identified stars -> plate solutions -> opposite pairs -> the station's
astronomical latitude and longitude (and, with the GNSS position, the deflection of the
vertical).  See ``docs/architecture.md`` for the data flow and the conventions.
"""
from ._version import __version__  # noqa: F401
from .errors import DzcError  # noqa: F401
