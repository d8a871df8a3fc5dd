"""The tests read recordings with the package's public reader (electrolocation.lab.rrd)."""

from electrolocation.lab.rrd import IncompleteRecording, Recording, Row, read_blueprint, read_rrd  # noqa: F401
