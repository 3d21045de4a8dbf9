"""Telemetry: the shared-memory ring the loop writes, and what reads it (Zenoh, MCAP)."""
