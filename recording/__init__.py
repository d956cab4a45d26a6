"""canflock.recording: the rig's rerun recordings (.rrd) as files.

Their layout (``layout``: the timeline, the panels, the blueprint), the rerun viewer
(``viewer``: find, spawn or check one), reading a recording back (``read``) and its picture
(``snapshot``: the headless rerun viewer where a Vulkan adapter exists, ``vulkan``, else a
matplotlib rendering of the recording's own data, ``plot``); an old part of a long recording
thinned in place for its retention (``thin``).
"""
