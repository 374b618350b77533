"""Levine (1981): the Landsat-D MSS control-point location error filter in local SOM coordinates."""
