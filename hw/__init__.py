"""ctrlbox.hw: the hardware path: the MAVLink dialect and serial link (``dialect``, ``link``), the
``hw`` target with its filter and safety stops (``target``), the device emulator behind a
pseudo-terminal (``emulator``, ``emulator_config``), ``.tlog`` replay (``tlog``), the commands
(``commands``: ``ctrlbox emulate``), and the firmware a rig runs (``firmware/``).

Installed as ``ctrlbox.hw``; the core never imports it."""
