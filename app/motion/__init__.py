"""Motion: the pure cores the service drives in ``active`` and ``tele_surgical`` (issue 12).

- :mod:`app.motion.constraints`: forbidden regions enforced on every commanded tool velocity (a
  velocity damper per region, the triglide's stroke and the speed limit, one small QP).
- :mod:`app.motion.teleop`: the surgeon's hand → the tool's commanded position (incremental,
  clutched, deadman and watchdog, conditioned), on explicit time.

The placement of the serial arm over a task's path is numeric core: :mod:`calib_core.inverse_kinematics`.
None of this reads a clock, a device or the database; the runtime wires it (docs/motion.md).
"""
