"""groundstation.link (placeholder; see docs/architecture.md)."""
