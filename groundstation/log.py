"""groundstation.log (placeholder; see docs/architecture.md)."""
