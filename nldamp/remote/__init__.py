"""The operator's side of a running loop: telemetry, commands, the monitor and its recordings."""
