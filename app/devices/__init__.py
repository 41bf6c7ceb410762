"""Device adapters for physical hardware (see docs/hardware.md): the SCORBOT controller over a
serial port (:mod:`app.devices.scorbot`) and a simulated controller speaking the same bytes on a
pseudo-terminal (:mod:`app.devices.acl_sim`)."""
