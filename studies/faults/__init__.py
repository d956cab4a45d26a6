"""The fault campaign on the real rig (``canflock faults``)."""
