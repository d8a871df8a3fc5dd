"""The physical rig over serial: GRBL gantry client, sensor board client, rig backend.

- ``link``: line-oriented serial ports (``serial.serial_for_url``) and the rig's errors;
- ``grbl_protocol``: GRBL 1.1 messages, code tables, the line parser;
- ``grbl``: the GRBL 1.1 client (``GrblClient``);
- ``board``: the sensor board's protocol EBP/1 (``PROTOCOL.md``) and its client;
- ``config``: the rig config file and the tank <-> machine frame;
- ``rig``: ``RigBackend``, the estimator's backend on the rig;
- ``grbl_sim``, ``board_sim``, ``virtual``: the simulated devices and the virtual rig on pseudo-terminals;
"""
