"""A stage worker for the service tests: ``workers.worker`` whose stages can be held, so that a
test can kill or cancel a worker while a stage runs. Only the tests know about holds.

``PROSE_TEST_HOLD="stage:seconds:armfile[,...]"``: the next run of ``stage`` sleeps ``seconds``
(while its progress says running) when ``armfile`` exists; the run consumes the file, so a retry
is not held. Run by a pool: ``WorkerPool(..., module="tests.service.slow_worker")``.

The hold named ``extract`` sleeps inside the decode stage, right after the upload's archive has
been extracted (its files are on disk), so a test can kill a worker mid-extraction.
"""

from __future__ import annotations

import os
import sys
import time

import prose.io.capture.archive
import workers.run
import workers.worker

_execute = workers.run._execute
_extract_members = prose.io.capture.archive._extract_members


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


def held_extract_members(*args, **kwargs):
    out = _extract_members(*args, **kwargs)
    hold("extract")
    return out


if __name__ == "__main__":
    prose.io.capture.archive._extract_members = held_extract_members
    workers.run._execute = held_execute  # run_stage looks its stage function up at each call
    sys.exit(workers.worker.main())
