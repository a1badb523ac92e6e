"""The skip policy for bad input: a source raises pipeline.errors.DataError for anything malformed, and
`SkipReport.handle` either re-raises it (`data.on_error=raise`) or counts it by reason (`skip`), so the manifest can
say what was dropped and why.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from pipeline.config import OnError
from pipeline.errors import DataError


@dataclass
class SkipReport:
    on_error: OnError = OnError.skip
    counts: Counter = field(default_factory=Counter)
    examples: dict[str, str] = field(default_factory=dict)  # first message per reason

    def __post_init__(self) -> None:
        self.on_error = OnError(self.on_error)

    def handle(self, err: DataError) -> None:
        """Raise (on_error=raise) or record the error and let the caller drop the sample or file."""
        if self.on_error == "raise":
            raise err
        self.counts[err.reason] += 1
        self.examples.setdefault(err.reason, str(err))

    def skip(self, reason: str, message: str = "") -> None:
        """A sample dropped by design (too short a track, ...), never an error."""
        self.counts[reason] += 1
        if message:
            self.examples.setdefault(reason, message)

    def as_dict(self) -> dict:
        return {"counts": dict(sorted(self.counts.items())), "examples": dict(sorted(self.examples.items()))}
