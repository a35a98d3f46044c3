"""The API's routers, one module per resource: submissions (POST /register, POST /scans), jobs,
scans, health (healthz, readyz, metrics)."""
