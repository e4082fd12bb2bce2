"""Shipped data: vehicle TOML files and the reference DBC (installed as ``pathtrackd.config``)."""
