"""The physical rig over serial: GRBL gantry client, sensor board client, rig backend.

- ``link``: line-oriented serial ports (``serial.serial_for_url``) and the rig's errors;
- ``grbl_protocol``: GRBL 1.1 messages, code tables, the line parser;
- ``grbl``: the GRBL 1.1 client (``GrblClient``), with ``grbl_recovery`` (alarms, an operator's hold) and
  ``grbl_errors`` (its errors, ``SoftLimits``);
- ``board``: the sensor board's protocol EBP/1 (``PROTOCOL.md``) and its client;
- ``config``: the rig config file and the tank <-> machine frame;
- ``rig``: ``RigBackend``, the estimator's backend on the rig;
- ``grbl_sim``, ``board_sim``, ``virtual``: the simulated devices and the virtual rig on pseudo-terminals;
  the simulated GRBL keeps its state in one ``grbl_state.GrblState`` that ``grbl_realtime``, ``grbl_control``,
  ``grbl_system``, ``grbl_gcode`` (with ``grbl_block``) and ``grbl_stepper`` take explicitly (docs/rig.md).
"""
