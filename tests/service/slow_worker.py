"""A stage worker for the service tests: ``workers.worker`` whose stages can be held, so that a
test can kill or cancel a worker while a stage runs. Only the tests know about holds.

``PROSE_TEST_HOLD="stage:seconds:armfile[,...]"``: the next run of ``stage`` sleeps ``seconds``
(while its progress says running) when ``armfile`` exists; the run consumes the file, so a retry
is not held. Run by a pool: ``WorkerPool(..., module="tests.service.slow_worker")``.
"""

from __future__ import annotations

import os
import sys
import time

import workers.run
import workers.worker

_execute = workers.run._execute


def hold(stage: str) -> None:
    for spec in filter(None, os.environ.get("PROSE_TEST_HOLD", "").split(",")):
        name, seconds, armfile = spec.split(":", 2)
        if name != stage:
            continue
        try:
            os.unlink(armfile)
        except FileNotFoundError:
            continue
        time.sleep(float(seconds))


def held_execute(spec, *args, **kwargs):
    hold(spec.name)
    return _execute(spec, *args, **kwargs)


if __name__ == "__main__":
    workers.run._execute = held_execute  # run_stage looks its stage function up at each call
    sys.exit(workers.worker.main())
