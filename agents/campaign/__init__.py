"""The Table 1 campaign: runs of (algorithm, dataset, seed) and their identity, folders and results
(``runs``, ``results``), the protocol's rules and findings (``protocol``), the table's cells and
its rendering (``cells``, ``render``), the settings rule of ``recoil`` (``recoil_settings``), and
the Ray driver with its status grid (``sweep``) behind ``imitate-sweep`` (``cli``).

Analyses and reports read runs through ``runs`` and results through ``results``; only ``cli``
imports the Ray driver."""
