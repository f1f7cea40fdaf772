"""HTTP routers, one per concern: registration, health (healthz/readyz/metrics), models."""
