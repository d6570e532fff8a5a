"""Transports chosen by URL: serial and any pyserial URL, Zenoh, and an in-memory pair."""
