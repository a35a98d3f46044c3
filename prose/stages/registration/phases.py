"""Wall time per phase of one registration (the result's ``timings_s``)."""

from __future__ import annotations

import time
from contextlib import contextmanager


class PhaseClock:
    """Exclusive wall time per named phase: ``with clock("vote"): ...``; a phase nested in another
    is counted in its own entry only, not twice. ``t``: seconds per phase name."""

    def __init__(self) -> None:
        self.t: dict[str, float] = {}
        self._nested: list[float] = []

    @contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        self._nested.append(0.0)
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            self.t[name] = self.t.get(name, 0.0) + elapsed - self._nested.pop()
            if self._nested:
                self._nested[-1] += elapsed
