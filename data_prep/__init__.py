"""Scenes into NAVSIM-shaped Samples: the sources (highway_env, commonroad, navsim, scenarionet, registered in
sources.py), camera rendering, and the webdataset shards and streams the stages read (docs/data.md)."""
