"""protocol.codec (placeholder; see docs/architecture.md)."""
