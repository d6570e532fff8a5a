"""groundstation.poisson (placeholder; see docs/architecture.md)."""
