"""groundstation.hj (placeholder; see docs/architecture.md)."""
