"""The jobs layer, under both the API (``service``) and the workers (``workers``), above ``prose``.

- ``records``: typed job records (:class:`~jobs.records.JobRecord`) and their Redis codec, with a
  synchronous store (workers) and an async one (API);
- ``keys``: every Redis key the service writes; ``queues``: the RQ queues and job functions;
- ``planning``: the stage jobs of a job, chained; ``submission``: checking and creating a job;
- ``cancel``: stopping the stage jobs of a canceled or failed job;
- ``webhooks``: signed completion callbacks (``jobs.webhooks.deliver`` is an RQ job);
- ``store``: the artifact store; ``settings``: ``PROSE_*`` settings; ``metrics``: Prometheus series.
"""
