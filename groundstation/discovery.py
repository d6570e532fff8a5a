"""groundstation.discovery (placeholder; see docs/architecture.md)."""
