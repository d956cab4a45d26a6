"""Sweeps: how the network changes synchronization (``canflock experiment``)."""
