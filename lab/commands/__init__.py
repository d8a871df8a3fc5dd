"""The ``electrolocate`` subcommands, one module per area: localise, tables, twin, rig."""
