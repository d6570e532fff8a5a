"""protocol.signing (placeholder; see docs/architecture.md)."""
