"""Geodesy: coordinate frames through pyproj (geodetic, ECEF, UTM, local East-North-Up)."""
