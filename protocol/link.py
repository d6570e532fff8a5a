"""protocol.link (placeholder; see docs/architecture.md)."""
