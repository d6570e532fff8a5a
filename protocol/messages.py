"""protocol.messages (placeholder; see docs/architecture.md)."""
