"""Zenoh: the wire to a simulator process, the backend that drives it."""
