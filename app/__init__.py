"""panoloc: visual geolocalization of perspective photos against 360° panoramas."""

__version__ = "0.1.0"
