"""Sweeps shipped with canflock (``canflock experiment list``; TOML data files)."""
