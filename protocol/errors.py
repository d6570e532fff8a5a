"""protocol.errors (placeholder; see docs/architecture.md)."""
