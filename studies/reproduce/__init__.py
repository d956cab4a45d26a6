"""The reproduction of the paper's simulation section (``canflock reproduce``).

``design`` (the grid of runs, the paper's claims), ``runs`` (the plan, running it, writing the
output folder), ``findings`` (the numbers behind each finding; texts in ``findings.toml``),
``report`` (report.md from ``report.md.j2``), ``figures`` (the figure set, as a table) and
``recording`` (a run as the rig's rerun recording).
"""
