"""groundstation.paths (placeholder; see docs/architecture.md)."""
