"""The API's routers, one module per resource: submissions (POST /register, POST /scans), jobs, report,
scans, health (healthz, readyz, metrics)."""
