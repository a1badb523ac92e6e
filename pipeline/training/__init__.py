"""Supervised training of the planner: the Lightning module, the webdataset DataModule, the SFT run (fit.py)."""
