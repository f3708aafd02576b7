"""System identification: the plant model fitted to a rig from the rig's own logs.

``ctrlbox excite`` drives the rig with a known signal; ``ctrlbox identify LOG... --out rig.toml``
fits the CasADi model's parameters to the logged encoder angles (grey-box, multiple shooting,
ipopt), says how sure it is (95 % intervals, correlations, the Fisher information's condition
number), and ``--validate`` scores the fit on runs it did not see; ``--params rig.toml`` then
runs every command on the identified rig.

- :mod:`~ctrlbox.identify.logs`: the logs as angle and voltage series (``.rrd`` here, ``.tlog``
  through the entry-point group ``ctrlbox.logs``, which ``ctrlbox.hw`` fills);
- :mod:`~ctrlbox.identify.fit`: the estimation and its uncertainty;
- :mod:`~ctrlbox.identify.validate`: free-run fit and prediction errors on held-out logs;
- :mod:`~ctrlbox.identify.report`: the preset file, the plots and the report;
- :mod:`~ctrlbox.identify.command`: ``ctrlbox identify``.
"""
