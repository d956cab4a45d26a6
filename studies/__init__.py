"""canflock.studies: what is built from runs of the rig and of the simulator.

``reproduce`` (the paper's simulation section: figures, report, findings), ``experiments``
(sweeps of network conditions in virtual time, on the real-time rig or on vcan, with the
virtual-time network engine) and ``faults`` (the fault campaign on the real rig). Report
prose is template text filled from data (``canflock.studies.report``).
"""
