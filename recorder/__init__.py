"""The recorder: the logger process that writes a fleet run to one MCAP file."""
