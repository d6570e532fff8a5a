"""groundstation.mission (placeholder; see docs/architecture.md)."""
