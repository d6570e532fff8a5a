"""groundstation.arena (placeholder; see docs/architecture.md)."""
