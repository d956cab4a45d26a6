"""canflock.rig: what a rig is, as files describe it.

``Rig`` (the control scenario, its ``[bus]``, ``[network]`` and ``[leader]`` tables),
scenario files (TOML in, a validated ``Rig`` out, one clear error naming the key), the
shipped presets, sweep files and the shipped sweeps. No bus, no processes, no clock.
"""
